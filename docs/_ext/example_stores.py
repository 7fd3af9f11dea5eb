"""Small results stores for the executed examples of the documentation.

Written with the fake runner of :mod:`ristretto_grid.grid.testing` (plausible numbers, NOT
physics) through :func:`ristretto_grid.analysis.testing.write_store`: the same grids, store
format and analysis code as real sweeps, in a few seconds. Each ablation switch scales the
outer fibers' rho_star by a fixed factor so that the budgets have terms to show.
"""
from __future__ import annotations

import warnings
from pathlib import Path
from typing import Dict

import numpy as np

from ristretto_grid.analysis.testing import diverged
from ristretto_grid.grid.expand import expand
from ristretto_grid.grid.provenance import provenance
from ristretto_grid.grid.store import Store
from ristretto_grid.grid.testing import fake_record


def write_store(path: Path, overrides, runner=None, modify=None) -> Path:
    """:func:`ristretto_grid.analysis.testing.write_store` with the records written in one batch."""
    from ristretto_grid.grid.testing import fake_simulate

    runner = runner or fake_simulate
    plan = expand(list(overrides))
    prov = dict(provenance())
    prov["code_version"] = "docs-example"
    st = Store.create(Path(path), plan, prov, command="docs example store " + " ".join(overrides))
    items = []
    for i, p in enumerate(plan.points):
        rec = runner(p.config)
        if modify is not None:
            rec = modify(p, rec)
        items.append((i, rec, {"host": "docs", "worker": "", "start_time": "", "end_time": "", "run_wall_s": 0.0,
                               "attempts": 1, "code_version": "docs-example"}))
    st.write_runs(items)
    return Path(path)


def _factor(cfg) -> float:
    f = 1.0 + 0.05 * (int(cfg["seed"]) - 2)
    if cfg["noise"]["enabled"] and cfg["noise"]["rwfs"]:
        f *= 1.6
    if cfg["noise"]["enabled"] and cfg["noise"]["bwfs"]:
        f *= 1.3
    if cfg["atmosphere"]["chromatic_shift"]:
        f *= 1.0 + 0.4 * float(cfg["airmass"])
    if cfg["ablation"]["ideal_sensor"]:
        f *= 0.6
    if cfg["ablation"]["lag_free"]:
        f *= 0.5
    x = cfg["xao"]
    if x["controller"] == "predictive":
        f *= 0.7
    if x["gain_mode"] == "optimized":
        f *= 0.85
    if cfg["lwe"]["enabled"]:
        f *= 1.8
    return f


def demo_runner(config, progress=None):
    """fake_record with rho_star of the outer fibers scaled by the switches (NOT physics)."""
    rec = fake_record(config).copy(deep=True)
    a = np.array(rec["rho_star"].values)
    a[1:] *= _factor(config)
    rec["rho_star"] = (rec["rho_star"].dims, a)
    if "rho_star_mean" in rec:
        rec["rho_star_mean"] = a[1:].mean()
    return rec


def _analysis_modify(point, rec):
    c = point.config
    if c["condition"]["name"] == "p90" and c["xao"]["delay_frames"] == 2:
        return diverged(point, rec)
    return rec


def write_example_stores(folder: Path) -> Dict[str, Path]:
    """The stores of the example notebooks under ``folder`` (rewritten each build)."""
    import shutil

    folder = Path(folder)
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {
            "smoke": write_store(folder / "smoke.zarr", ["grid=smoke"], modify=_analysis_modify),
            "study": write_store(folder / "study.zarr", ["grid=study", "condition=p10,p50,p90", "airmass=1.0,2.0",
                                                          "xao.rate_hz=2000.0", "seed=1,2"], runner=demo_runner),
            "budget": write_store(folder / "budget.zarr", ["grid=budget", "condition=p50", "airmass=1.25",
                                                            "seed=1,2"],
                                  runner=demo_runner),
            "controllers": write_store(folder / "controllers.zarr", ["grid=controllers", "condition=p10,p50",
                                                                        "xao.rate_hz=2000.0", "seed=1,2"],
                                       runner=demo_runner),
            "lwe": write_store(folder / "lwe.zarr", ["grid=lwe", "seed=1"], runner=demo_runner),
        }
