"""Regression checks that one bad seed cannot pass: the sanity of every ok run (NaN, inf,
physical bounds) and the seed-by-seed comparison of seed-ensemble members
(ristretto_grid/analysis/compare.py, conf/compare.yaml), and ``show`` flagging impossible values.

Faults (NaN, -1, x1000, x1.5) are injected into one seed of a 3-seed ensemble, in stores written
with the fake runner and in a copy of the committed nightly baseline (real simulator numbers).
The ensemble-mean test alone misses every one of them (the outlier inflates its own standard
error: the mean moves about 1 standard error), so each test also says which check caught it.
"""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import zarr

from ristretto_grid.analysis.compare import Tolerances, compare_stores
from ristretto_grid.analysis.testing import write_store
from ristretto_grid.config import ConfigError
from ristretto_grid.grid.commands import results_table
from ristretto_grid.grid.expand import expand
from ristretto_grid.grid.store import open_store

ROOT = Path(__file__).resolve().parents[1]
BASELINE = ROOT / "results" / "baselines" / "nightly.zarr"
FAULTS = {"NaN": lambda v: v * np.nan, "-1": lambda v: v * 0 - 1.0, "x1000": lambda v: v * 1000.0,
          "x1.5": lambda v: v * 1.5}


def _bad_seed(point) -> bool:
    return (point.config["xao"]["delay_frames"] == 2 and point.config["seed"] == 2)


def _inject(variable, fault, where=_bad_seed):
    """A ``modify`` applying ``fault`` to ``variable`` of the runs ``where(point)``, by default one
    seed (the outer fibers of a per-fiber variable)."""
    def modify(point, rec):
        if not where(point):
            return rec
        rec = rec.copy(deep=True)
        v = np.array(rec[variable].values, dtype=float)
        if "fiber" in rec[variable].dims:
            v[1:] = FAULTS[fault](v[1:])
        else:
            v = FAULTS[fault](v)
        rec[variable] = (rec[variable].dims, v)
        return rec
    return modify


@pytest.fixture(scope="module")
def plan():
    return expand(["grid=smoke", "condition=p90", "seed=1,2,3"])      # 2 grid points x 3 seeds


@pytest.fixture(scope="module")
def base(tmp_path_factory, plan):
    return write_store(tmp_path_factory.mktemp("base") / "base.zarr", plan=plan)


def _means_only() -> Tolerances:
    t = Tolerances.load()
    t.paired = False
    return t


@pytest.mark.parametrize("variable", ["rho_star", "wfe_nm"])
@pytest.mark.parametrize("fault", list(FAULTS))
def test_one_bad_seed_regresses_and_the_means_alone_miss_it(base, plan, tmp_path, variable, fault):
    bad = write_store(tmp_path / "bad.zarr", plan=plan, modify=_inject(variable, fault))
    bad_id = next(p.run_id for p in plan.points if _bad_seed(p))
    cmp = compare_stores(bad, base)
    assert cmp.n_ensembles == 2 and cmp.n_paired == 6
    assert cmp.regressed
    assert not any(e.regressed for e in cmp.ensembles)            # within ~1 standard error of the means
    assert {c.run_id for c in cmp.seed_changes} == {bad_id}       # only the injected seed
    assert {c.variable for c in cmp.seed_changes} == {variable}
    assert all(bad_id in r for r in cmp.regressions)
    invalid = {v.run_id for v in cmp.invalid if not v.baseline}
    # NaN and -1 are also impossible values; x1000 and x1.5 stay in bounds: the seed check alone
    assert invalid == ({bad_id} if fault in ("NaN", "-1") else set())
    old = compare_stores(bad, base, _means_only())
    assert old.regressed == (fault in ("NaN", "-1"))                # without the seed check only sanity


def test_seed_check_is_against_the_tolerance_of_the_run_number(base, plan, tmp_path):
    # rho_star's tolerance is 10 %: +8 % in one seed passes, +12 % regresses
    for factor, regressed in ((1.08, False), (1.12, True)):
        FAULTS["f"] = lambda v, f=factor: v * f
        try:
            s = write_store(tmp_path / f"s{factor}.zarr", plan=plan, modify=_inject("rho_star", "f"))
        finally:
            del FAULTS["f"]
        cmp = compare_stores(s, base)
        assert cmp.regressed == regressed, cmp.summary()


def test_impossible_values_regress_outside_ensembles_too(tmp_path):
    plan = expand(["grid=smoke"])                                  # one seed per point: no ensemble
    base = write_store(tmp_path / "base.zarr", plan=plan)
    for variable, fault, why in (("rho_star", "-1", "outside [0, 1]"), ("wfe_nm", "NaN", "NaN"),
                                 ("strehl", "x1000", "outside [0, 1]")):
        one = lambda p: p.config["xao"]["delay_frames"] == 2 and p.config["condition"]["name"] == "p90"  # noqa: E731
        bad = write_store(tmp_path / f"{variable}.zarr", plan=plan, modify=_inject(variable, fault, one))
        cmp = compare_stores(bad, base)
        assert cmp.n_ensembles == 0
        inv = [v for v in cmp.invalid if not v.baseline]
        assert len(inv) == 1 and inv[0].variable == variable and why in inv[0].why, cmp.invalid
        assert any(r.startswith(f"invalid value: {variable}") for r in cmp.regressions)
        # the baseline's impossible values are a note, not a regression
        back = compare_stores(base, bad)
        assert [v.baseline for v in back.invalid] == [True]
        assert not any(r.startswith("invalid value") for r in back.regressions)


def test_an_infinite_value_is_invalid(base, plan, tmp_path):
    FAULTS["inf"] = lambda v: v * np.inf
    try:
        bad = write_store(tmp_path / "inf.zarr", plan=plan, modify=_inject("wfe_nm", "inf"))
    finally:
        del FAULTS["inf"]
    cmp = compare_stores(bad, base)
    assert [v.why for v in cmp.invalid] == ["inf"] and cmp.regressed


def _copy_with(tmp_path, variable, run, fault) -> Path:
    """A copy of the committed nightly baseline with ``fault`` applied to ``variable`` of run index ``run``."""
    out = tmp_path / "nightly.zarr"
    shutil.copytree(BASELINE, out)
    a = zarr.open_array(str(out / variable), mode="r+")
    a[run] = FAULTS[fault](np.asarray(a[run], dtype=float))
    return out


@pytest.mark.parametrize("fault", list(FAULTS))
def test_one_bad_seed_of_the_real_nightly_baseline_is_caught(tmp_path, fault):
    ds = open_store(BASELINE)
    ok = [i for i, s in enumerate(ds["status"].values) if str(s) == "ok"]
    run = ok[1]
    bad = _copy_with(tmp_path, "rho_star_mean", run, fault)
    cmp = compare_stores(bad, BASELINE)
    rid = str(ds["run"].values[run])
    assert cmp.regressed and cmp.n_ensembles == 16 and cmp.n_paired == 48
    assert {c.run_id for c in cmp.seed_changes} == {rid}
    assert not any(e.regressed for e in cmp.ensembles)


def test_the_real_baseline_has_no_impossible_values_and_passes_against_itself():
    # its central fiber's planet coupling is NaN in every run: structural, not a fault
    cmp = compare_stores(BASELINE, BASELINE)
    assert cmp.invalid == [] and cmp.seed_changes == [] and not cmp.regressed


def test_show_flags_a_grid_point_with_an_impossible_value(plan, tmp_path):
    bad = write_store(tmp_path / "bad.zarr", plan=plan, modify=_inject("rho_star_mean", "-1"))
    lines = results_table(open_store(bad)).splitlines()
    flagged = [ln for ln in lines if "INVALID: rho_star_mean=-1.0e+00 outside [0, 1] (seed=2)" in ln]
    assert len(flagged) == 1 and not flagged[0].rstrip().endswith(" ok")
    assert sum(ln.rstrip().endswith(" ok") for ln in lines) == 1     # the other grid point
    assert lines[-1].startswith("INVALID: 1 ok runs hold values no run can have")


def test_tolerance_file_switches_the_seed_check_off_and_bounds_are_validated(tmp_path):
    f = tmp_path / "t.yaml"
    f.write_text("ensemble: {paired: false}\nbounds: {wfe_nm: null, strehl: [0, 2]}\n")
    t = Tolerances.load(f)
    assert t.paired is False and "wfe_nm" not in t.bounds and t.bounds["strehl"] == (0.0, 2.0)
    assert Tolerances.load().paired is True and Tolerances.load().bounds["rho_star"] == (0.0, 1.0)
    for bad in ("bounds: {strehl: [1, 0]}", "bounds: {strehl: 3}", "ensemble: {paired: 1}", "bounds: [1]"):
        f.write_text(bad + "\n")
        with pytest.raises(ConfigError):
            Tolerances.load(f)


def test_bless_refuses_a_store_with_an_impossible_value(plan, tmp_path):
    from ristretto_grid.analysis.baseline import BlessError, bless
    bad = write_store(tmp_path / "bad.zarr", plan=plan, modify=_inject("wfe_nm", "-1"))
    with pytest.raises(BlessError, match=r"1 ok runs hold impossible values \(first: wfe_nm = -1, outside >= 0"):
        bless(bad, directory=tmp_path / "baselines")
    assert not (tmp_path / "baselines" / "smoke.zarr").exists()


def test_a_nan_every_seed_of_a_config_has_is_not_a_fault(plan, tmp_path):
    # the p90 / delay 1 point reports no wfe_low_order_nm in any seed (a quantity it does not
    # compute), the other point does: nothing is invalid, in compare, show or bless
    none = lambda p: p.config["xao"]["delay_frames"] == 1       # noqa: E731
    store = write_store(tmp_path / "s.zarr", plan=plan, modify=_inject("wfe_low_order_nm", "NaN", none))
    cmp = compare_stores(store, store)
    assert cmp.invalid == [] and not cmp.regressed
    assert "INVALID" not in results_table(open_store(store))
