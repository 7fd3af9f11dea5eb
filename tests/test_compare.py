"""Regression comparison of two stores, the baseline blessing and the nightly pipeline.

Stores are written in-process with the fake runner of ristretto_grid/grid/testing.py (no
simulator, no Dask; numbers plausible but NOT physics), so every expected outcome below is
known exactly: the fake record is a deterministic function of the config (seed included).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ristretto_grid import record as rrec
from ristretto_grid.analysis.baseline import BlessError, bless
from ristretto_grid.analysis.compare import Tolerances, compare_stores, markdown, write_report
from ristretto_grid.analysis.testing import diverged, scaled, write_store
from ristretto_grid.cli import main
from ristretto_grid.config import ConfigError
from ristretto_grid.grid.store import open_store
from ristretto_grid.grid.testing import fake_record

ROOT = Path(__file__).resolve().parents[1]
P90_D2 = lambda p: p.config["condition"]["name"] == "p90" and p.config["xao"]["delay_frames"] == 2   # noqa: E731


@pytest.fixture(scope="module")
def smoke(smoke_plan):
    """The smoke grid (2 conditions x 2 loop settings): tests/conftest.py's smoke_plan."""
    return smoke_plan


@pytest.fixture(scope="module")
def base(smoke_store):
    """The smoke grid, all ok (tests/conftest.py)."""
    return smoke_store


@pytest.fixture(scope="module")
def div(tmp_path_factory, smoke):
    """The smoke grid with its p90 / delay 2 run diverged."""
    return write_store(tmp_path_factory.mktemp("div") / "div.zarr", plan=smoke,
                       modify=lambda p, r: diverged(p, r) if P90_D2(p) else r)


def test_a_store_passes_against_itself_bit_identical(base):
    cmp = compare_stores(base, base)
    assert not cmp.regressed and cmp.regressions == []
    assert len(cmp.matched) == 4 and len(cmp.identical) == 4
    assert not (cmp.missing or cmp.added or cmp.status_changes or cmp.changes or cmp.within)
    # the default tolerances: couplings relative, Strehl absolute, timing never compared
    t = cmp.tolerances.variables
    assert t["rho_star"].rel == 0.10 and t["rho_planet"].rel == 0.02 and t["strehl"].abs == 0.01
    assert "wall_s" not in cmp.compared and "ms_per_frame" not in cmp.compared
    assert {"wall_s", "ms_per_frame", "calibration_s", "run_wall_s"} <= set(cmp.tolerances.never)
    assert {"rho_star", "rho_planet", "strehl", "wfe_nm"} <= set(cmp.compared)
    assert "OK" in markdown(cmp)


def test_same_code_and_seed_give_bit_identical_stores_different_seed_does_not(base, smoke, tmp_path):
    # Determinism of the analysis side: the same (fake) computation stored twice compares exactly
    # equal, although the timing (wall_s) differs; a different seed is caught by --exact.
    again = write_store(tmp_path / "again.zarr", plan=smoke)
    cmp = compare_stores(again, base, exact=True)
    assert not cmp.regressed and len(cmp.identical) == 4
    other = tmp_path / "seed.zarr"
    # same identities (run ids) but the numbers of seed 2: a changed random stream
    write_store(other, plan=smoke, modify=lambda p, r: fake_record({**p.config, "seed": 2}))
    cmp = compare_stores(other, base, exact=True)
    assert cmp.regressed and len(cmp.identical) == 0


def test_an_injected_change_beyond_tolerance_regresses_and_one_within_does_not(base, smoke, tmp_path):
    bad = write_store(tmp_path / "bad.zarr", plan=smoke,
                      modify=scaled("rho_star", 1.25, where=P90_D2, fibers=slice(1, None)))
    cmp = compare_stores(bad, base)
    assert cmp.regressed
    assert len(cmp.changes) == 1
    c = cmp.changes[0]
    assert c.variable == "rho_star" and "p90" in c.label and c.regressed
    assert c.rel == pytest.approx(0.25, rel=1e-9)               # exactly the injected +25 %
    assert c.n_bad == 6 * 5 and c.n_elements == 7 * 5           # outer fibers x wavelengths
    assert c.element.startswith("[fiber=") and "nm" in c.element
    assert len(cmp.identical) == 3
    # +5 % is within the 10 % tolerance of rho_star: reported as a deviation, not a regression
    small = write_store(tmp_path / "small.zarr", plan=smoke,
                        modify=scaled("rho_star", 1.05, where=P90_D2, fibers=slice(1, None)))
    cmp = compare_stores(small, base)
    assert not cmp.regressed and len(cmp.within) == 1 and not cmp.changes
    assert cmp.deviations[0].variable == "rho_star" and cmp.deviations[0].ratio == pytest.approx(0.5, rel=1e-6)
    # ... but it is not bit-identical: a regression of the determinism check
    assert compare_stores(small, base, exact=True).regressed
    # a tolerance file loosens rho_star to 30 %: the +25 % passes
    tol = tmp_path / "tol.yaml"
    tol.write_text("variables:\n  rho_star: {rel: 0.30}\n")
    t = Tolerances.load(tol)
    assert t.variables["rho_star"].rel == 0.30 and t.variables["strehl"].abs == 0.01   # merged over defaults
    assert not compare_stores(bad, base, t).regressed


def test_strehl_is_compared_absolutely(base, smoke, tmp_path):
    # fake Strehl ~0.6-0.9: +0.02 absolute is beyond 0.01 whatever its relative size
    plus = lambda p, r: r.assign(strehl=r["strehl"] + 0.02) if P90_D2(p) else r   # noqa: E731
    cmp = compare_stores(write_store(tmp_path / "s.zarr", plan=smoke, modify=plus), base)
    assert [c.variable for c in cmp.changes] == ["strehl"]
    assert cmp.changes[0].limit == pytest.approx(0.01) and cmp.changes[0].n_bad == 5


def test_missing_and_new_runs_are_listed_missing_regresses(base, tmp_path):
    old = write_store(tmp_path / "old.zarr", ["grid=smoke", "seed=1,2"])
    new = write_store(tmp_path / "new.zarr", ["grid=smoke", "seed=2,3"])
    cmp = compare_stores(new, old)
    assert len(cmp.matched) == 4 and len(cmp.identical) == 4
    assert sorted(r.label.split()[-1] for r in cmp.missing) == ["seed=1"] * 4
    assert sorted(r.label.split()[-1] for r in cmp.added) == ["seed=3"] * 4
    assert cmp.regressed and all("missing run" in r for r in cmp.regressions)
    # only new runs (a superset of the baseline, whose runs are those of seed 1): reported,
    # not a regression
    cmp = compare_stores(old, base)
    assert len(cmp.added) == 4 and not cmp.missing and not cmp.regressed and len(cmp.identical) == 4
    md = markdown(cmp)
    assert "## New runs" in md and "seed=2" in md


def test_a_changed_config_is_reported_as_identity_changed_and_label_matching_compares(base, tmp_path):
    # xao.leak is not an axis: the labels stay, every run identity changes
    leak = write_store(tmp_path / "leak.zarr", ["grid=smoke", "xao.leak=0.01"])
    cmp = compare_stores(leak, base)
    assert len(cmp.missing) == 4 and len(cmp.added) == 4 and cmp.regressed
    assert len(cmp.renamed) == 4 and all(any(d.startswith("xao.leak") for d in diffs) for _, _, diffs in cmp.renamed)
    cmp = compare_stores(leak, base, match="label")      # the fake ignores the leak: same numbers
    assert not cmp.regressed and len(cmp.identical) == 4


def test_status_changes_are_regressions_in_both_directions(base, div):
    cmp = compare_stores(div, base)
    assert cmp.regressed and len(cmp.status_changes) == 1
    s = cmp.status_changes[0]
    assert (s.base.status, s.new.status) == ("ok", "diverged") and "injected" in s.new.reason
    assert len(cmp.identical) == 3 and not cmp.changes
    # a case that must stay diverged and now converges is a regression too
    back = compare_stores(base, div)
    assert back.regressed and (back.status_changes[0].base.status, back.status_changes[0].new.status) == ("diverged", "ok")
    # diverged in both: same status, nothing compared, no regression
    assert not compare_stores(div, div).regressed


def test_seed_ensembles_compare_means_in_standard_errors(tmp_path):
    from ristretto_grid.grid.expand import expand

    ov = expand(["grid=smoke", "condition=p90", "seed=1,2,3,4"])     # 2 grid points x 4 seeds
    old = write_store(tmp_path / "old.zarr", plan=ov)
    # every run carries the numbers of another seed. Single elements change beyond tolerance
    # (rho_star has 5 % noise per element in the fake); each member's run number (the mean of
    # the outer fibers and wavelengths) stays within it, and the ensemble means do not move more
    # than their scatter allows: no regression.
    shuffled = write_store(tmp_path / "shuffled.zarr", plan=ov,
                           modify=lambda p, r: fake_record({**p.config, "seed": p.config["seed"] + 100}))
    cmp = compare_stores(shuffled, old)
    assert cmp.n_ensembles == 2 and cmp.n_paired == 8 and not cmp.seed_changes
    assert cmp.changes and not any(c.regressed for c in cmp.changes)          # members: judged by the means
    assert cmp.ensembles and not any(e.regressed for e in cmp.ensembles)
    assert not cmp.regressed
    # a systematic +50 % on rho_star of one grid point: its ensemble mean regresses
    worse = write_store(tmp_path / "worse.zarr", plan=ov, modify=scaled("rho_star", 1.5, where=P90_D2))
    cmp = compare_stores(worse, old)
    reg = [e for e in cmp.ensembles if e.regressed]
    assert len(reg) == 1 and reg[0].variable == "rho_star" and "delay_frames=2" in reg[0].label
    assert all(e.n_new == 4 and e.n_base == 4 and e.n_se > 3 for e in reg)
    assert cmp.regressed and any("seed-ensemble mean rho_star" in r for r in cmp.regressions)


def test_bad_tolerance_files_are_refused(tmp_path):
    for text, words in (("variables:\n  wall_s: {rel: 0.1}\n", "never compared"),
                        ("variables:\n  rho_star: {relative: 0.1}\n", "unknown keys"),
                        ("tolerance: 1\n", "unknown keys"),
                        ("variables:\n  rho_star: {rel: -1}\n", ">= 0")):
        p = tmp_path / "t.yaml"
        p.write_text(text)
        with pytest.raises(ConfigError, match=words):
            Tolerances.load(p)


def test_compare_cli_exit_codes_and_report(base, div, tmp_path, capsys):
    assert main(["compare", str(base), str(base)]) == 0
    report = tmp_path / "report"
    assert main(["compare", str(div), str(base), "--report", str(report)]) == 1
    out = capsys.readouterr().out
    assert "REGRESSION" in out and "ok -> diverged" in out
    md = (report / "report.md").read_text()
    assert "**REGRESSION**" in md and "## Status changes" in md and "changes.png" in md
    assert (report / "changes.png").stat().st_size > 1000
    js = json.loads((report / "comparison.json").read_text())
    assert js["regressed"] and js["status_changes"][0]["new"] == "diverged"
    assert main(["compare", str(tmp_path / "nope.zarr"), str(base)]) == 2
    bad = tmp_path / "bad.yaml"
    bad.write_text("variables: {wall_s: 0.1}\n")
    assert main(["compare", str(base), str(base), "--tolerances", str(bad)]) == 2


def test_bless_copies_with_provenance_and_keeps_history(base, smoke, tmp_path, capsys):
    d = tmp_path / "baselines"
    assert main(["bless", str(base), "--dir", str(d), "-m", "first"]) == 0
    target = d / "smoke.zarr"                        # named after the store's grid by default
    ds = open_store(target)
    prov = ds.attrs["baseline"]
    assert prov["source_store"] == str(Path(base).resolve()) and prov["message"] == "first"
    assert prov["blessed_by"] and prov["blessed_at"] and prov["code_version"]
    assert prov["runs"]["ok"] == 4 and prov["store_code_version"] == "test"
    side = json.loads((d / "smoke.json").read_text())
    assert side["blessed_at"] == prov["blessed_at"] and side["history"] == []
    cmp = compare_stores(base, target, exact=True)   # the (compacted) copy reads back identically
    assert not cmp.regressed and len(cmp.identical) == 4
    # without the images (compare never reads them), named in the provenance
    images = {k for k, v in open_store(base).data_vars.items() if "focal_x" in v.dims or "psd_kx" in v.dims}
    assert images and images <= set(prov["dropped_variables"]) and not set(prov["dropped_variables"]) & set(ds.variables)
    # no more files than the original (one chunk per variable; a format-2 store already has
    # one shard file per variable)
    n_files = lambda p: sum(1 for f in Path(p).rglob("*") if f.is_file())   # noqa: E731
    assert n_files(target) <= n_files(base)
    p2 = bless(base, directory=d, message="second")
    assert p2["history"][0]["message"] == "first" and p2["bytes"] < 2 * 2**20
    assert not any(p.name.startswith(".") for p in d.iterdir())      # no temporary copy left
    # a store with runs not done cannot be blessed
    from ristretto_grid.grid.provenance import provenance
    from ristretto_grid.grid.store import Store

    Store.create(tmp_path / "pending.zarr", smoke, provenance())
    with pytest.raises(BlessError, match="not done"):
        bless(tmp_path / "pending.zarr", directory=d)
    assert main(["bless", str(tmp_path / "pending.zarr"), "--dir", str(d)]) == 2


def test_committed_baseline_folder_is_not_ignored_by_git():
    out = subprocess.run(["git", "check-ignore", "-q", "results/baselines/nightly.zarr/zarr.json"],
                         cwd=ROOT, capture_output=True)
    assert out.returncode == 1, "results/baselines/ must be committable (.gitignore)"


def test_nightly_grid_is_small_and_representative():
    from ristretto_grid.grid.expand import expand

    plan = expand(["grid=nightly"])
    cfgs = [p.config for p in plan.points]
    assert len(cfgs) == 60
    assert sorted({c["seed"] for c in cfgs}) == [1, 2, 3]                         # >= 3 seeds: ensembles
    assert {c["fidelity"]["name"] for c in cfgs} == {"quick"}
    assert {c["condition"]["name"] for c in cfgs} == {"p10", "p90"}                 # good and bad seeing
    assert {c["xao"]["rate_hz"] for c in cfgs} == {2000.0, 4000.0}                  # both rates
    assert all(c["duration_s"] > c["xao"]["t_switch_s"] for c in cfgs)             # both WFS act
    assert all(c["xao"]["bwfs"]["enabled"] for c in cfgs)
    div = [c for c in cfgs if c["xao"]["gain"] >= 2.0]                              # the must-diverge case
    assert div and all(c["xao"]["delay_frames"] == 2 for c in div)
    # the adaptive control laws, one step each: optimized gains and the predictor
    laws = {(c["xao"]["gain_mode"], c["xao"]["controller"]) for c in cfgs}
    assert laws == {("fixed", "integrator"), ("optimized", "integrator"), ("fixed", "predictive")}
    frames = sum(c["duration_s"] * c["xao"]["rate_hz"] for c in cfgs if c not in div)
    assert frames <= 72000          # the nightly grid's frame budget (its CPU time: docs/findings/tests.md)


def test_nightly_pipeline_runs_blesses_and_flags_a_regression(tmp_path):
    # The sweep finds the (fake, complete) store done and computes nothing, so no simulator runs.
    # Three axes pinned on the command line (extra arguments go to the sweep): 5 runs.
    from ristretto_grid.grid.expand import expand

    pins = ["condition=p10", "xao.rate_hz=2000.0", "seed=1"]
    plan = expand(["grid=nightly"] + pins)
    assert len(plan.points) == 5
    store = write_store(tmp_path / "night.zarr", plan=plan)
    base_dir = tmp_path / "baselines"
    env = dict(os.environ, NIGHTLY_STORE=str(store), NIGHTLY_BASELINE=str(base_dir / "nightly.zarr"),
               NIGHTLY_REPORT=str(tmp_path / "report"), NIGHTLY_FIGURES="0",
               RISTRETTO_GRID=f"{sys.executable} -m ristretto_grid.cli")
    run = lambda: subprocess.run([str(ROOT / "pipelines" / "nightly")] + pins, env=env, capture_output=True,   # noqa: E731
                                 text=True, timeout=120)
    r = run()
    assert r.returncode == 3, r.stdout + r.stderr                    # no baseline yet
    assert "ristretto-grid bless" in r.stderr
    bless(store, directory=base_dir)
    # tonight: the must-diverge case (gain 2.5, delay 2) of p10 at 2 kHz converged
    tonight = write_store(tmp_path / "tonight.zarr", plan=plan,
                          modify=lambda p, r: fake_record(p.config) if "gain=2.5" in p.label else r)
    env["NIGHTLY_STORE"] = str(tonight)
    r = run()
    assert r.returncode == 1, r.stdout + r.stderr
    assert "diverged -> ok" in r.stdout
    md = (tmp_path / "report" / "report.md").read_text()
    assert "gain=2.5" in md and "## Status changes" in md
