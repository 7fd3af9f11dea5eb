"""The controllers figure and table on a fake controllers store with known
values: means and standard errors over the seeds exactly, error bars drawn, gaps and statuses."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ristretto_grid.analysis import controllers as ctl

CONDS = {"p10": 0, "p50": 1, "p90": 2}
LAWS = {law: i for i, law in enumerate(ctl.LAWS)}
SETTINGS = {(2000.0, 1, 1.0): 0, (2000.0, 2, 0.4): 1, (4000.0, 1, 1.0): 2, (4000.0, 2, 0.4): 3}
SEED_STEP = {1: -1.0, 2: 0.0, 3: 1.0}     # per-seed offsets: mean 0, sample std 1


def _point(cfg):
    x = cfg["xao"]
    return (cfg["condition"]["name"], (float(x["rate_hz"]), int(x["delay_frames"]), float(x["gain"])),
            (x["gain_mode"], x["controller"]), int(cfg["seed"]))


def rho_base(cond, setting, law):
    return 1e-5 * (1 + CONDS[cond]) * (1 + 0.5 * SETTINGS[setting]) * (1 + 0.25 * LAWS[law])


def t_base(cond, setting, law):
    return 0.1 * (1 + CONDS[cond]) * (2 + SETTINGS[setting]) * (1 + 0.1 * LAWS[law])


# one point with one run diverged (seed 3), one with all three diverged
ONE_DIVERGED = ("p50", (4000.0, 1, 1.0), ("fixed", "predictive"))
ALL_DIVERGED = ("p90", (2000.0, 2, 0.4), ("optimized", "integrator"))


def _modify(point, rec):
    from ristretto_grid.analysis.testing import diverged

    cond, setting, law, seed = _point(point.config)
    if (cond, setting, law) == ALL_DIVERGED or ((cond, setting, law) == ONE_DIVERGED and seed == 3):
        return diverged(point, rec)
    rec = rec.copy(deep=True)
    r = rho_base(cond, setting, law) * (1 + 0.02 * SEED_STEP[seed])
    t = t_base(cond, setting, law) * (1 + 0.05 * SEED_STEP[seed])
    rec["rho_star"][:] = r                 # every fiber and wavelength: the outer mean is r
    rec["rho_star_mean"] = r
    rec["relative_integration_time"] = t
    return rec


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    from ristretto_grid.analysis.testing import write_store
    from ristretto_grid.grid.store import open_store

    p = write_store(tmp_path_factory.mktemp("ctl") / "controllers.zarr", ["grid=controllers", "seed=1,2,3"],
                    modify=_modify)
    return p, open_store(p)


def test_coordinates_of_the_grid(store):
    _, ds = store
    for name in ("condition", "rate_hz", "delay_frames", "gain", "xao_gain_mode", "xao_controller", "seed"):
        assert name in ds.coords, name
    assert set(np.asarray(ds.airmass.values, float)) == {1.25}


def test_summary_means_and_standard_errors(store):
    _, ds = store
    s = ctl.controllers_summary(ds)
    assert len(s) == 48 and list(s["condition"].unique()) == ["p10", "p50", "p90"]
    for r in s.itertuples(index=False):
        key = (r.condition, (float(r.rate_hz), int(r.delay_frames), float(r.gain)), (r.xao_gain_mode, r.xao_controller))
        rb, tb = rho_base(*key), t_base(*key)
        if key == ALL_DIVERGED:
            assert r.n_ok == 0 and r.statuses == "diverged 3"
            assert math.isnan(r.rho_star_mean) and math.isnan(r.t_rel_se)
        elif key == ONE_DIVERGED:             # seeds 1, 2: mean (1 - 0.02/2) rb, se = |d| / 2 (n = 2)
            assert r.n_ok == 2 and r.statuses == "ok 2, diverged 1"
            assert r.rho_star_mean == pytest.approx(rb * 0.99, rel=1e-12)
            assert r.rho_star_se == pytest.approx(rb * 0.02 / 2, rel=1e-9)
            assert r.t_rel_se == pytest.approx(tb * 0.05 / 2, rel=1e-9)
        else:                                 # seeds 1..3: mean rb, sample std 0.02 rb, se = std / sqrt(3)
            assert r.n_ok == 3 and r.statuses == "ok 3"
            assert r.rho_star_mean == pytest.approx(rb, rel=1e-12)
            assert r.rho_star_se == pytest.approx(0.02 * rb / math.sqrt(3), rel=1e-9)
            assert r.t_rel_mean == pytest.approx(tb, rel=1e-12)
            assert r.t_rel_se == pytest.approx(0.05 * tb / math.sqrt(3), rel=1e-9)


def test_mean_se_conventions():
    assert ctl.mean_se([1.0, 2.0, 3.0, np.nan]) == (2.0, pytest.approx(1 / math.sqrt(3)), 3)
    m, se, n = ctl.mean_se([5.0])
    assert (m, n) == (5.0, 1) and math.isnan(se)
    assert ctl.mean_se([])[2] == 0


def test_figure_draws_the_error_bars_and_the_requirement(store):
    from matplotlib.container import ErrorbarContainer

    _, ds = store
    s = ctl.controllers_summary(ds)
    fig = ctl.controllers_figure(ds, s)
    axes = [a for a in fig.axes if a.get_visible()]
    assert len(axes) == 6                      # rho_star and t_rel x 3 conditions
    top = axes[:3]                             # p10, p50, p90: the data checks below tell them apart
    for i, ax in enumerate(axes):
        bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
        assert len(bars) == 4, (i, len(bars))   # one per law
        line = 1e-4 if i < 3 else 1.0
        assert any(np.allclose(l.get_ydata(), line) for l in ax.get_lines() if l.get_linestyle() == "--")
    # the p10 rho_star panel: each law's bars span mean -+ se at the 4 loop settings
    ax = top[0]
    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    for law, c in zip(ctl.LAWS, bars):
        seg = c.lines[2][0].get_segments()
        assert len(seg) == 4
        for setting, sg in zip(sorted(SETTINGS, key=lambda t: SETTINGS[t]), seg):
            rb = rho_base("p10", setting, law)
            se = 0.02 * rb / math.sqrt(3)
            np.testing.assert_allclose(sorted([sg[0][1], sg[1][1]]), [rb - se, rb + se], rtol=1e-9)
    # the all-diverged point: 3 bars in its law on the p90 panel, and an x at the bottom
    c = [c for c in top[2].containers if isinstance(c, ErrorbarContainer)][LAWS[ALL_DIVERGED[2]]]
    assert len(c.lines[2][0].get_segments()) == 3
    assert any(l.get_marker() == "x" for l in top[2].get_lines())


def test_table_and_report(store, tmp_path):
    p, ds = store
    s = ctl.controllers_summary(ds)
    md = ctl.controllers_table(ds, s)
    lines = md.strip().splitlines()
    assert len(lines) == 2 + 48
    rb = rho_base("p10", (2000.0, 1, 1.0), ("fixed", "integrator"))
    tb = t_base("p10", (2000.0, 1, 1.0), ("fixed", "integrator"))
    se_r, se_t = 0.02 * rb / math.sqrt(3), 0.05 * tb / math.sqrt(3)
    assert lines[2] == (f"| p10 | 2000 | 1 | 1 | fixed | integrator | 3 / 3 | {rb:.3e} ± {se_r:.1e} "
                        f"| {tb:.3e} ± {se_t:.1e} | ok 3 |")
    assert any("| 0 / 3 | - | - | diverged 3 |" in l for l in lines)
    assert any("| 2 / 3 |" in l and "ok 2, diverged 1" in l for l in lines)
    out = ctl.make_controllers_report(p, tmp_path / "rep")
    assert out["figure"].stat().st_size > 10_000
    text = out["markdown"].read_text()
    assert "(controllers.png)" in text and md in text


def test_not_a_controllers_store(smoke_store):
    from ristretto_grid.grid.store import open_store

    with pytest.raises(KeyError, match="xao_gain_mode"):
        ctl.controllers_summary(open_store(smoke_store))


def test_pipeline_script(store, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    p, _ = store
    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "out"
    r = subprocess.run(["bash", str(root / "pipelines" / "controllers_report"), str(p), str(out)],
                       capture_output=True, text=True, env={**os.environ, "PYTHON": sys.executable})
    assert r.returncode == 0, r.stdout + r.stderr
    assert (out / "controllers.png").exists() and (out / "controllers.md").exists()
    r = subprocess.run(["bash", str(root / "pipelines" / "controllers_report"), str(tmp_path / "none.zarr")],
                       capture_output=True, text=True, env={**os.environ, "PYTHON": sys.executable})
    assert r.returncode == 2 and "no store" in r.stdout
