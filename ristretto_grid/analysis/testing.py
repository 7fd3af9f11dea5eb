"""Small results stores for tests, demos and the notebook, written without Dask or the simulator.

:func:`write_store` expands a grid exactly as ``ristretto-grid sweep`` does
(:func:`ristretto_grid.grid.expand.expand`), creates the store with
:class:`ristretto_grid.grid.store.Store` and writes each run's record in this process, using a
runner of :mod:`ristretto_grid.grid.testing` (plausible numbers, NOT physics).  ``modify``
lets a test inject a change into chosen runs (a regression, a divergence).
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import xarray as xr

from .. import record as rrec
from ..grid.expand import expand
from ..grid.provenance import provenance
from ..grid.store import Store
from ..grid.testing import fake_simulate


def write_store(path: Any, overrides: Sequence[str] = ("grid=smoke",),
                runner: Optional[Callable[..., xr.Dataset]] = None,
                modify: Optional[Callable[[Any, xr.Dataset], xr.Dataset]] = None,
                code_version: str = "test", plan: Any = None) -> Path:
    """Write a complete store at ``path`` for the sweep ``overrides``; returns the path.

    ``runner(config) -> record`` defaults to :func:`ristretto_grid.grid.testing.fake_simulate`;
    ``modify(point, record) -> record`` is applied to each record before it is stored
    (``point.run_id``, ``point.label``, ``point.config`` tell which run it is).  ``plan``: an
    already expanded ``expand(overrides)`` (skips composing the grid again).
    """
    runner = runner or fake_simulate
    plan = plan if plan is not None else expand(list(overrides))
    prov = dict(provenance())
    prov["code_version"] = code_version
    st = Store.create(Path(path), plan, prov, command="write_store " + " ".join(overrides))
    for i, p in enumerate(plan.points):
        with warnings.catch_warnings():   # failed records average all-NaN couplings
            warnings.simplefilter("ignore", RuntimeWarning)
            rec = runner(p.config)
        if modify is not None:
            rec = modify(p, rec)
        meta = {"host": "test", "worker": "", "start_time": "", "end_time": "", "run_wall_s": 0.0,
                "attempts": 1, "code_version": code_version}
        st.write_run(i, rec, meta)
    return Path(path)


def diverged(point: Any, rec: xr.Dataset) -> xr.Dataset:
    """A ``modify`` that makes the run diverge (its record replaced by a failed one)."""
    wl = [float(w) for w in point.config["piaan"]["wavelengths_m"]]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return rrec.failed_record(rrec.STATUS_DIVERGED, "loop diverged (injected)", wl)


def scaled(variable: str, factor: float, where: Callable[[Any], bool] = lambda p: True,
           fibers: Optional[slice] = None) -> Callable[[Any, xr.Dataset], xr.Dataset]:
    """A ``modify`` that multiplies ``variable`` by ``factor`` in the runs ``where(point)``
    (only the fibers ``fibers`` of a per-fiber variable when given)."""
    def _modify(point: Any, rec: xr.Dataset) -> xr.Dataset:
        if not where(point) or variable not in rec:
            return rec
        rec = rec.copy(deep=True)
        if fibers is not None and "fiber" in rec[variable].dims:
            rec[variable][dict(fiber=fibers)] = rec[variable][dict(fiber=fibers)] * factor
        else:
            rec[variable] = rec[variable] * factor
        return rec

    return _modify
