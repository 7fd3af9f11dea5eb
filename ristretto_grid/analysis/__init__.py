"""Reading results stores: per-run tables, figures, comparison with a blessed baseline.

``tables``    one row per run (outer-fiber means, Strehl at 730 nm, relative integration time),
              one row per grid point (``points_frame``: mean and standard error over seeds),
              run selection, seed-ensemble identity
``figures``   the figures of ``ristretto-grid plot`` (matplotlib Figures, no pyplot)
``compare``   ``ristretto-grid compare``: per-variable tolerances, missing/new/changed runs,
              status changes, seed-ensemble means, the Markdown report
``baseline``  ``ristretto-grid bless``: the committed baseline and its provenance
``testing``   small fake stores for tests and demos (no simulator, no Dask)

::

    from ristretto_grid.grid import open_store
    from ristretto_grid.analysis import make_figures, compare_stores
    ds = open_store("results/nightly.zarr")
    make_figures(ds, "figures/")
    print(compare_stores("results/nightly.zarr", "results/baselines/nightly.zarr").summary())
"""
from __future__ import annotations

from typing import Any
import importlib

__all__ = ["make_figures", "compare_stores", "Tolerances", "bless", "runs_frame", "points_frame",
           "select_run"]

_WHERE = {"make_figures": "figures", "compare_stores": "compare", "Tolerances": "compare",
          "bless": "baseline", "runs_frame": "tables", "points_frame": "tables",
          "select_run": "tables"}


def __getattr__(name: str) -> Any:   # lazy: importing the package does not import matplotlib
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(name)
