"""The study pipeline: per-point budget by removal, paired by seed, against
numbers built into the runs; the report folder from the command line."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from ristretto_grid import record as rrec
from ristretto_grid.analysis import study as S
from ristretto_grid.analysis.tables import str_values
from ristretto_grid.analysis.testing import write_store
from ristretto_grid.grid.store import open_store
from ristretto_grid.grid.testing import fake_record

RUNNER = "cluster.runner=ristretto_grid.grid.testing:"
BASE = 1.0e-5     # rho_star of the outer fibers without noise and DAR, times (1 + 0.1 seed)
NOISE = 3.0e-5    # noise part, times (1 + 0.2 seed)
DAR = 2.0e-5      # DAR part, times (1 + 0.5 airmass)


def _expected(config) -> float:
    seed, air = int(config["seed"]), float(config["airmass"])
    v = BASE * (1 + 0.1 * seed)
    if config["noise"]["rwfs"]:
        v += NOISE * (1 + 0.2 * seed)
    if config["atmosphere"]["chromatic_shift"]:
        v += DAR * (1 + 0.5 * air)
    return v


def _runner(config):
    rs = _expected(config)
    rec = fake_record(config)
    values = {k: rec[k].values for k in ("rho_planet", "strehl", "wfe_nm", "wfe_low_order_nm", "status", "reason")}
    star = np.array(rec["rho_star"].values)
    star[1:] = rs
    values["rho_star"] = star
    # a WFE at 730 nm of sqrt(100^2 + (1e6 rs)^2) nm through its Marechal Strehl
    wl = np.asarray(rec["wavelength"].values, float)
    wfe730 = math.hypot(100.0, 1e6 * rs)
    values["strehl"] = np.exp(-(2 * np.pi * wfe730 * 1e-9 / wl) ** 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return rrec.make_record(values, wl)


@pytest.fixture(scope="module")
def study_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("study") / "study.zarr"
    return write_store(path, ["grid=study", "condition=p10,p50", "airmass=1.0,2.0", "xao.rate_hz=2000.0",
                              "seed=1,2,3"], runner=_runner)


def test_every_run_of_the_study_grid_is_one_of_its_three_variants(study_store):
    ds = open_store(study_store)
    names = S.study_variants(ds)
    # 2 conditions x 2 airmasses x 1 rate x 2 (delay, gain) x 3 variants x 3 seeds
    assert ds.sizes["run"] == 72
    assert {n: names.count(n) for n in set(names)} == {"full": 24, "no_dar": 24, "no_noise": 24}


def test_point_budget_is_the_paired_difference_by_seed_with_its_standard_error(study_store):
    ds = open_store(study_store)
    points = S.point_budgets(ds)
    assert len(points) == 8                       # 2 x 2 x 2 loop settings
    seeds = np.array([1, 2, 3])
    for p in points:
        assert p.seeds == [1, 2, 3]
        air = float(p.coords["airmass"])
        full = BASE * (1 + 0.1 * seeds) + NOISE * (1 + 0.2 * seeds) + DAR * (1 + 0.5 * air)
        noise = NOISE * (1 + 0.2 * seeds)         # full - no_noise, seed by seed
        f, n, d = p.full["rho_star_mean"], p.terms["noise"]["rho_star_mean"], p.terms["dar"]["rho_star_mean"]
        np.testing.assert_allclose(f.mean, full.mean(), rtol=1e-12)
        np.testing.assert_allclose(f.se, full.std(ddof=1) / math.sqrt(3), rtol=1e-9)
        np.testing.assert_allclose(n.mean, noise.mean(), rtol=1e-12)
        np.testing.assert_allclose(n.se, noise.std(ddof=1) / math.sqrt(3), rtol=1e-9)
        np.testing.assert_allclose(d.mean, DAR * (1 + 0.5 * air), rtol=1e-9)
        assert d.se < 1e-12 * d.mean             # the same DAR part at every seed: no scatter
        # WFE terms in quadrature: full^2 - variant^2 = (1e6 rs_full)^2 - (1e6 rs_variant)^2
        w = p.terms["noise"]["wfe_nm"].mean
        no_noise = full - noise
        expect = np.sqrt((1e6 * full) ** 2 - (1e6 * no_noise) ** 2).mean()
        np.testing.assert_allclose(w, expect, rtol=1e-6)
        rest, _ = S._rest(p, "rho_star_mean")
        np.testing.assert_allclose(rest, f.mean - n.mean - d.mean, rtol=1e-12)


def test_a_failed_run_drops_out_of_its_pairs_and_is_listed(tmp_path):
    def modify(point, rec):
        if point.config["seed"] == 2 and not point.config["noise"]["rwfs"]:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                return rrec.failed_record(rrec.STATUS_DIVERGED, "loop diverged (injected)",
                                          [float(w) for w in point.config["piaan"]["wavelengths_m"]])
        return rec

    path = write_store(tmp_path / "s.zarr", ["grid=study", "condition=p50", "airmass=1.0", "xao.rate_hz=2000.0",
                                             "xao.delay_frames=1", "xao.gain=1.0", "seed=1,2,3"],
                       runner=_runner, modify=modify)
    ds = open_store(path)
    (p,) = S.point_budgets(ds)
    assert p.terms["noise"]["rho_star_mean"].n == 2 and p.terms["dar"]["rho_star_mean"].n == 3
    seeds = np.array([1, 3])
    np.testing.assert_allclose(p.terms["noise"]["rho_star_mean"].mean, (NOISE * (1 + 0.2 * seeds)).mean(), rtol=1e-12)
    text = S.failures_table(ds)
    assert text.startswith("1 diverged of 9 runs.") and "| no_noise | 2 | diverged | loop diverged (injected) |" in text


def test_study_report_writes_the_figure_set_and_the_markdown(study_store, tmp_path):
    ds = open_store(study_store)
    out = S.study_report(ds, tmp_path / "rep", command="test", fourier=False, store_path=str(study_store))
    md = (out / "report.md").read_text()
    for name in ("rho_star_vs_seeing", "budget_per_point", "integration_time_map"):
        assert (out / "figures" / f"{name}.png").stat().st_size > 5000, name
        assert f"(figures/{name}.png)" in md
    assert "## Budget per grid point" in md and "## Failures" in md and "No run failed" in md
    assert md.count("\n| p10 |") == 4 and md.count("\n| p50 |") == 4     # one table row per grid point


def test_study_command_sweeps_and_reports(tmp_path):
    """End to end on the embedded cluster with the fake runner: sweep + report (Fourier columns
    included), then --report-only of the same store."""
    from ristretto_grid.cli import main

    store = tmp_path / "st.zarr"
    ov = ["condition=p50", "airmass=1.25", "xao.rate_hz=2000.0", "seed=1,2", RUNNER + "fake_simulate",
          f"store={store}", "cluster.n_workers=2"]
    assert main(["study", "--no-progress", *ov]) == 0
    out = tmp_path / "st.zarr-report"
    md = (out / "report.md").read_text()
    assert "12 runs (12 ok); 2 grid points; variants full, no_dar, no_noise; seeds [1, 2]" in md
    assert (out / "figures" / "e2e_vs_fourier_terms.png").exists()
    assert (out / "study.json").exists()
    assert main(["study", "--report-only", str(store), "--out", str(tmp_path / "again"), "--no-fourier"]) == 0
    assert (tmp_path / "again" / "report.md").exists()
    assert main(["study", "--report-only", str(tmp_path / "nope.zarr")]) == 2


def test_a_budget_store_reports_as_a_study_of_its_three_variants(tmp_path):
    """The ablation set of `ristretto-grid budget` holds full, no_dar and no_noise with the same
    run identities as the study's; its other variants (ideal sensor, lag-free ...) are none."""
    from ristretto_grid.analysis.budget import variant_names

    path = write_store(tmp_path / "b.zarr", ["grid=budget", "condition=p50", "airmass=1.25"], runner=_runner)
    ds = open_store(path)
    names = S.study_variants(ds)
    budget_names = variant_names(ds)
    assert sorted(n for n in names if n) == sorted(["full"] * 3 + ["no_dar"] * 3 + ["no_noise"] * 3)
    for n, b in zip(names, budget_names):
        assert n == (b if b in ("full", "no_dar", "no_noise") else None), (n, b)
    (p,) = S.point_budgets(ds)
    assert p.seeds == [1, 2, 3] and set(p.terms) == {"noise", "dar"}


def test_a_study_with_an_lwe_axis_gains_the_lwe_comparison(tmp_path):
    """`ristretto-grid study lwe=disabled,petal ...`: the report gets the LWE
    figure and table, with a no-atmosphere LWE-only point beside the turbulent ones."""
    def modify(point, rec):
        if point.config["lwe"]["name"] == "petal":
            rec = rec.copy(deep=True)
            rec["rho_star"][1:] = rec["rho_star"][1:] * 4.0
            rec["rho_star_mean"] = rec["rho_star_mean"] * 4.0
        return rec

    path = write_store(tmp_path / "l.zarr", ["grid=study", "lwe=disabled,petal", "condition=p50", "airmass=1.0",
                                             "atmosphere.enabled=true,false", "xao.rate_hz=2000.0",
                                             "xao.delay_frames=1", "xao.gain=1.0", "seed=1,2,3"],
                       runner=_runner, modify=modify)
    ds = open_store(path)
    assert len(S.point_budgets(ds)) == 4                 # 2 LWE modes x with / without atmosphere
    out = S.study_report(ds, tmp_path / "rep", fourier=False, store_path=str(path))
    md = (out / "report.md").read_text()
    assert "## Low-wind effect (full runs)" in md and (out / "figures" / "lwe.png").stat().st_size > 5000
    assert "| no atmosphere |" in md and "rho_star, petal" in md


def test_study_report_draws_the_focal_plane_and_psd_figures_per_loop_setting(tmp_path):
    # fake records (grid/testing.py) carry the focal-plane and PSD variables: one figure set per
    # loop setting (rate x (delay, gain): two at one rate) at p50 / airmass 1.25, the representative point
    path = write_store(tmp_path / "f.zarr", ["grid=study", "condition=p50,p90", "airmass=1.0,1.25",
                                             "xao.rate_hz=2000.0", "seed=1"])
    ds = open_store(path)
    reps = S.representative_runs(ds.isel(run=[i for i, v in enumerate(S.study_variants(ds)) if v == "full"]))
    assert len(reps) == 2
    for _, title, run in reps:
        i = str_values(ds["run"].values).index(run)
        assert str(ds["condition"].values[i]) == "p50" and float(ds["airmass"].values[i]) == 1.25, title
    out = S.study_report(ds, tmp_path / "rep", fourier=False, store_path=str(path))
    md = (out / "report.md").read_text()
    assert "## Focal plane, contrast and PSDs per loop setting (full runs)" in md
    for tag, title, _ in reps:
        assert f"### {title}" in md
        for name, _ in S.POINT_FIGURES:
            png = out / "figures" / f"{name}_{tag}.png"
            assert png.stat().st_size > 5000, png
            assert f"(figures/{name}_{tag}.png)" in md


def test_study_report_of_an_old_store_skips_the_focal_plane_figures_with_a_line(study_store, tmp_path):
    # the module's store has no focal-plane or PSD variables (an older store): skipped, not a crash
    out = S.study_report(open_store(study_store), tmp_path / "rep", fourier=False, store_path=str(study_store))
    md = (out / "report.md").read_text()
    assert "- coronagraph_psf: skipped: the store has no psf_coronagraph" in md
    assert "- temporal_psd: skipped: the store has no temporal_psd" in md
    assert not list((out / "figures").glob("coronagraph_psf_*.png"))
