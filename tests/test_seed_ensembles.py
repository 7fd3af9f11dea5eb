"""Seed ensembles: ``points_frame``, ``show`` and every figure give the mean and
the standard error over the ok seeds of a grid point (ristretto_grid/analysis/tables.py,
figures.py, grid/commands.py).

The store: the smoke grid (2 conditions x 2 loop settings) x the ablation axis
``atmosphere.chromatic_shift`` (true / false) x seeds 1, 2, 3 = 8 grid points of 3 runs, written
in-process with a runner that sets *known* numbers: in the outer fibers, at every wavelength,
rho_star = 1e-4 C F_seed (halved without the chromatic shift), rho_planet = 0.5 G_seed,
Strehl = S H_seed, wfe_nm = W F_seed, the PSF scaled by F_seed (C, S, W per point).  One point
has one diverged seed (2 ok), another two (1 ok).  The expected means and standard errors are
computed here with numpy (sample standard deviation, ddof=1, / sqrt(n)); a single-seed store
(conftest ``smoke_store``) must draw no error bar and print ``show`` as before.
"""
from __future__ import annotations

import math

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from matplotlib.container import ErrorbarContainer

from ristretto_grid import record as rrec
from ristretto_grid.analysis import figures as F
from ristretto_grid.analysis import tables as T
from ristretto_grid.analysis.testing import write_store
from ristretto_grid.grid.commands import results_table
from ristretto_grid.grid.store import open_store
from ristretto_grid.grid.testing import fake_record

F_SEED = {1: 0.9, 2: 1.0, 3: 1.25}       # rho_star, wfe_nm and PSF factors of the seeds
G_SEED = {1: 1.0, 2: 0.96, 3: 1.1}       # rho_planet
H_SEED = {1: 0.98, 2: 1.0, 3: 1.03}      # Strehl
C_POINT = {("p10", 1): 1.0, ("p10", 2): 1.5, ("p90", 1): 3.0, ("p90", 2): 4.0}
S_POINT = {("p10", 1): 0.8, ("p10", 2): 0.7, ("p90", 1): 0.5, ("p90", 2): 0.4}
W_POINT = {("p10", 1): 40.0, ("p10", 2): 50.0, ("p90", 1): 80.0, ("p90", 2): 95.0}
CHROM = "atmosphere_chromatic_shift"     # coordinate of the config key atmosphere.chromatic_shift (expand.coord_name)


def _point(cfg):
    return (cfg["condition"]["name"], int(cfg["xao"]["delay_frames"])), bool(cfg["atmosphere"]["chromatic_shift"])


def _dead_seeds(key, chrom):
    """Diverged seeds: p90/delay 2/full loses seed 3, p10/delay 2/no shift seeds 1 and 2."""
    return {(("p90", 2), True): {3}, (("p10", 2), False): {1, 2}}.get((key, chrom), set())


def known(key, chrom, seed):
    """The numbers a run reports: (rho_star, rho_planet, strehl, wfe_nm); None if diverged."""
    if seed in _dead_seeds(key, chrom):
        return None
    rs = 1e-4 * C_POINT[key] * F_SEED[seed] * (1.0 if chrom else 0.5)
    return rs, 0.5 * G_SEED[seed], S_POINT[key] * H_SEED[seed], W_POINT[key] * F_SEED[seed]


def known_runner(config, progress=None):
    wl = [float(w) for w in config["piaan"]["wavelengths_m"]]
    key, chrom = _point(config)
    seed = int(config["seed"])
    vals = known(key, chrom, seed)
    if vals is None:
        return rrec.failed_record(rrec.STATUS_DIVERGED, "loop diverged (injected)", wl)
    rs, rp, st, wfe = vals
    rec = fake_record(config)
    values = {k: rec[k].values for k in rec.data_vars
              if k not in ("rho_star_mean", "rho_planet_mean", "relative_integration_time")}
    values["rho_star"] = np.full((rrec.N_FIBERS, len(wl)), rs)
    values["rho_star"][0] = 0.8
    values["rho_planet"] = np.full((rrec.N_FIBERS, len(wl)), rp)
    values["rho_planet"][0] = 0.01
    values["strehl"] = np.full(len(wl), st)
    values["wfe_nm"] = wfe
    values["psf_730"] = np.asarray(rec["psf_730"].values) * F_SEED[seed]
    coords = {k: rec[k].values for k in ("time", "mode", "psf_y", "psf_x")}
    return rrec.make_record(values, wl, coords=coords)


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    path = tmp_path_factory.mktemp("seeds") / "seeds.zarr"
    return open_store(write_store(path, ["grid=smoke", "seed=1,2,3", "atmosphere.chromatic_shift=true,false"],
                                  runner=known_runner))


@pytest.fixture(scope="module")
def one_seed(smoke_store):
    return open_store(smoke_store)


@pytest.fixture(scope="module")
def seeds_fourier(seeds):
    return F.fourier_comparison(seeds)


def _se(v):
    v = np.asarray(v, float)
    return float(np.std(v, ddof=1) / np.sqrt(v.size)) if v.size >= 2 else math.nan


def _errorbars(fig):
    return [c for ax in fig.axes for c in ax.containers if isinstance(c, ErrorbarContainer)]


def _half_lengths(container):
    """Half lengths of the vertical bars of an ErrorbarContainer (its y errors)."""
    (segs,) = [c.get_segments() for c in container.lines[2]][-1:]
    return np.array([abs(s[1][1] - s[0][1]) / 2 for s in segs])


# --------------------------------------------------------------------------- points_frame
def test_points_frame_means_and_standard_errors_by_hand(seeds):
    pf = T.points_frame(seeds)
    assert len(pf) == 8 and pf.index.name == "point"            # 4 points x the ablation axis: not by seed alone
    assert "seed" not in pf.columns and CHROM in pf.columns and "condition" in pf.columns
    fr = T.runs_frame(seeds)
    for _, row in pf.iterrows():
        key, chrom = (row["condition"], int(row["delay_frames"])), bool(row[CHROM])
        ok = [s for s in (1, 2, 3) if known(key, chrom, s) is not None]
        assert row["n_runs"] == 3 and row["n_ok"] == len(ok)
        assert row["status"] == ("ok" if len(ok) == 3 else f"diverged {3 - len(ok)}/3")
        assert len(row["runs"]) == 3 and {fr.loc[r, "seed"] for r in row["runs"]} == {1, 2, 3}
        v = np.array([known(key, chrom, s) for s in ok])            # (seed, quantity)
        rs, rp, st, wfe = v.T
        t_rel = (rs / 1e-4) * (0.5 / rp) ** 2
        for q, x in (("rho_star", rs), ("rho_planet", rp), ("strehl", st), ("strehl_730", st),
                     ("wfe_nm", wfe), ("t_rel", t_rel)):
            np.testing.assert_allclose(row[q], x.mean(), rtol=1e-12, err_msg=q)
            if len(ok) >= 2:
                np.testing.assert_allclose(row[f"{q}_se"], _se(x), rtol=1e-9, err_msg=q)
                assert row[f"{q}_se"] > 0
            else:
                assert math.isnan(row[f"{q}_se"]), q                # one ok seed: no standard error
    # the by-hand numbers of one point: rho_star of p90 / delay 1 / full = 3e-4 x (0.9, 1.0, 1.25)
    row = pf[(pf["condition"] == "p90") & (pf["delay_frames"] == 1) & pf[CHROM]].iloc[0]
    assert row["rho_star"] == pytest.approx(3e-4 * 3.15 / 3, rel=1e-12)
    assert row["rho_star_se"] == pytest.approx(3e-4 * np.sqrt(((0.9 - 1.05) ** 2 + 0.05 ** 2 + 0.2 ** 2) / 2 / 3),
                                               rel=1e-9)
    # runs_frame(mean_over_seeds=True) is the same table
    import pandas as pd

    pd.testing.assert_frame_equal(T.runs_frame(seeds, mean_over_seeds=True), pf)


def test_points_frame_of_a_single_seed_store_is_one_row_per_run(one_seed):
    pf = T.points_frame(one_seed)
    fr = T.runs_frame(one_seed)
    assert len(pf) == len(fr) == 4 and (pf["n_runs"] == 1).all()
    np.testing.assert_array_equal(pf["rho_star"].to_numpy(), fr["rho_star"].to_numpy())
    assert np.isnan(pf["rho_star_se"].to_numpy()).all()


def test_point_status_names_the_worst_runs_first():
    assert T.point_status(["ok", "ok"]) == "ok"
    assert T.point_status(["ok", "diverged", "ok"]) == "diverged 1/3"
    assert T.point_status(["diverged", "failed", ""]) == "failed 1/3, diverged 1/3, not done 1/3"


# --------------------------------------------------------------------------- show
def test_show_prints_mean_and_standard_error_of_the_seeds(seeds):
    text = results_table(seeds)
    lines = text.splitlines()
    assert lines[-1].startswith("mean ± standard error over 2-3 seeds")
    assert "one ok seed: its value alone" in lines[-1]
    rows = {tuple(ln.split()[:4]): ln for ln in lines[2:-1]}
    assert len(rows) == 8
    # p90 / delay 1 / full: rho_star 1.050e-04 ± 0.xxxe-04, to the mean's last digit
    m, se = 3e-4 * 3.15 / 3, _se(3e-4 * np.array([0.9, 1.0, 1.25]))
    row = rows[("p90", "1", "1.0", "True")]
    assert f"{m:.3e} ± {se / 1e-4:.3f}e-04" in row, row
    st = 0.5 * np.array([0.98, 1.0, 1.03])
    assert f"{st.mean():.3f} ± {_se(st):.3f}" in row and "3/3" in row
    # the point with one ok seed: the value alone
    row = rows[("p10", "2", "0.4", "False")]
    assert "±" not in row and f"{1e-4 * 1.5 * 1.25 * 0.5:.3e}" in row and "1/3" in row and "DIVERGED" in row


def test_show_of_a_single_seed_store_is_unchanged(one_seed):
    text = results_table(one_seed)
    assert "±" not in text and "standard error" not in text
    lines = text.splitlines()
    assert lines[0].split() == ["condition", "delay_frames", "gain", "rho_star", "rho_planet", "strehl", "t_rel",
                                "runs", "status"]
    assert len(lines) == 2 + 4 and all(ln.split()[-2:] == ["1/1", "ok"] for ln in lines[2:])


# --------------------------------------------------------------------------- figures
def test_rho_star_vs_seeing_error_bars_are_the_standard_errors(seeds, one_seed):
    fig = F.rho_star_vs_seeing(seeds)
    bars = _errorbars(fig)
    assert bars
    # the line p10..p90 of delay 1, full: means and standard errors over the 3 seeds
    (ax,) = [a for a in fig.axes if a.get_title() == "airmass 1"]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    ln = lines[f"delay 1, gain 1, {CHROM}=True"]
    want = [1e-4 * c * np.mean(list(F_SEED.values())) for c in (C_POINT[("p10", 1)], C_POINT[("p90", 1)])]
    np.testing.assert_allclose(ln.get_ydata(), want, rtol=1e-12)
    se = [_se(1e-4 * c * np.array(list(F_SEED.values()))) for c in (C_POINT[("p10", 1)], C_POINT[("p90", 1)])]
    match = [b for b in bars if np.allclose(b.lines[2][0].get_segments()[0][0][1], want[0] - se[0], rtol=1e-9)]
    assert len(match) == 1 and np.allclose(_half_lengths(match[0]), se, rtol=1e-9)
    assert not _errorbars(F.rho_star_vs_seeing(one_seed))


def test_linestyle_by_draws_the_ablation_dashed_in_the_loop_colour(seeds):
    fig = F.rho_star_vs_seeing(seeds, linestyle_by=CHROM)
    (ax,) = [a for a in fig.axes if a.get_title() == "airmass 1"]
    data = [ln for ln in ax.get_lines() if len(ln.get_xdata()) == 2 and ln.get_marker() == "o"]
    solid = [ln for ln in data if ln.get_linestyle() == "-"]
    dashed = [ln for ln in data if ln.get_linestyle() == "--"]
    assert len(solid) == 2 and len(dashed) == 2                      # 2 loop settings x (full, no shift)
    assert {ln.get_label() for ln in solid} == {"delay 1, gain 1", "delay 2, gain 0.4"}   # CHROM not a line key
    for s in solid:                                                   # same colour, the no-shift values
        (d,) = [d for d in dashed if d.get_color() == s.get_color()]
        key = ("p10", 1) if s.get_label().startswith("delay 1") else ("p10", 2)
        np.testing.assert_allclose(s.get_ydata()[0], np.mean([known(key, True, k)[0] for k in (1, 2, 3)]), rtol=1e-12)
        ok = [k for k in (1, 2, 3) if known(key, False, k) is not None]
        np.testing.assert_allclose(d.get_ydata()[0], np.mean([known(key, False, k)[0] for k in ok]), rtol=1e-12)
    assert F.style_order([False, True]) == [True, False]
    assert F.style_order(["no_dar", "full", "ablated"]) == ["full", "ablated", "no_dar"]
    assert F.style_order([2.0, 1.0, 2.0]) == [1.0, 2.0]
    with pytest.raises(ValueError, match="not a run coordinate"):
        F.rho_star_vs_seeing(seeds, linestyle_by="colour")
    with pytest.raises(ValueError, match="not a run coordinate"):
        F.rho_star_vs_seeing(seeds, linestyle_by="rho_star")
    fr = T.runs_frame(seeds)
    fr["five_values"] = np.arange(len(fr)) % 5
    with pytest.raises(ValueError, match="at most 4"):
        F.rho_star_vs_seeing(seeds, fr, linestyle_by="five_values")


def test_planet_vs_strehl_one_point_per_grid_point_with_x_and_y_errors(seeds, one_seed):
    fig = F.planet_vs_strehl(seeds)
    (ax,) = [a for a in fig.axes if a.get_title()]
    nw = seeds.sizes["wavelength"]
    pts = [ln for ln in ax.get_lines() if ln.get_label().endswith(" nm")]
    assert len(pts) == nw and all(len(ln.get_xdata()) == 8 for ln in pts)   # 8 grid points, not 24 runs
    bars = _errorbars(fig)
    assert len(bars) == nw and all(b.has_xerr and b.has_yerr for b in bars)
    st = 0.5 * np.array([0.98, 1.0, 1.03])                             # p90 / delay 1: S = 0.5
    assert np.any(np.isclose(pts[0].get_xdata(), st.mean(), rtol=1e-12))
    rp = 0.5 * np.array([1.0, 0.96, 1.1])
    assert np.any(np.isclose(_half_lengths(bars[0]), _se(rp), rtol=1e-9))
    assert not _errorbars(F.planet_vs_strehl(one_seed))


def test_integration_time_map_cells_say_mean_and_standard_error(seeds, one_seed):
    fig = F.integration_time_map(seeds)
    cells = {t.get_text() for ax in fig.axes for t in ax.texts}
    rs = 3e-4 * np.array([0.9, 1.0, 1.25])
    t = (rs / 1e-4) * (0.5 / (0.5 * np.array([1.0, 0.96, 1.1]))) ** 2   # p90 / delay 1 / full
    assert f"{t.mean():.2g}±{_se(t):.1g}" in cells, cells
    t1 = (1e-4 * 1.5 * 1.25 * 0.5 / 1e-4) * (0.5 / (0.5 * 1.1)) ** 2   # the point with one ok seed
    assert f"{t1:.2g}" in cells
    cells = {t.get_text() for ax in F.integration_time_map(one_seed).axes for t in ax.texts}
    assert cells and not any("±" in c for c in cells)


def test_point_couplings_average_the_seeds_of_the_chosen_point(seeds, one_seed):
    run = T.select_run(seeds, sel={"condition": "p90", "delay_frames": "1", CHROM: "True"})
    fig = F.point_couplings(seeds, run)
    a1 = fig.axes[0]
    c = 1e-4 * C_POINT[("p90", 1)] * np.array(list(F_SEED.values()))
    (mean_line,) = [ln for ln in a1.get_lines() if ln.get_label().startswith("outer mean")]
    np.testing.assert_allclose(mean_line.get_ydata(), c.mean(), rtol=1e-12)
    (bar,) = _errorbars(fig)
    np.testing.assert_allclose(_half_lengths(bar), _se(c), rtol=1e-9)
    # the point with one ok seed: that seed alone, no error bar
    run = T.select_run(seeds, sel={"condition": "p10", "delay_frames": "2", CHROM: "False"})
    fig = F.point_couplings(seeds, run)
    assert not _errorbars(fig)
    fig = F.point_couplings(one_seed, T.select_run(one_seed))
    assert not _errorbars(fig)


def test_psf_is_the_mean_image_of_the_seeds(seeds, one_seed):
    run = T.select_run(seeds, sel={"condition": "p10", "delay_frames": "1", CHROM: "True"})
    fig = F.psf(seeds, run)
    (im,) = fig.axes[0].get_images()
    idx = T.point_of(seeds, run)
    imgs = np.asarray(seeds["psf_730"].isel(run=idx).transpose("run", "psf_y", "psf_x").values, float)
    np.testing.assert_allclose(np.asarray(im.get_array()), np.log10(imgs.mean(axis=0)), rtol=1e-12)
    assert _errorbars(fig)                                               # profile: s.e. over the seeds
    assert not _errorbars(F.psf(one_seed, T.select_run(one_seed)))


def test_e2e_vs_fourier_one_point_per_grid_point_fourier_seed_independent(seeds, seeds_fourier, one_seed):
    cmp = seeds_fourier
    # the Fourier model does not depend on the seed: equal values within every grid point
    n_ok = int((np.asarray(T.str_values(seeds["status"].values)) == "ok").sum())
    for idx in F._cmp_points(cmp):
        for q in ("rho_star_mean_fourier", "strehl_fourier", "wfe_nm_fourier"):
            v = np.asarray(cmp[q].values, float)[idx]
            assert np.isfinite(v).all() and (v == v[0]).all(), q
    assert len(F._cmp_points(cmp)) == 8 and cmp.sizes["run"] == n_ok == 21
    fig = F.e2e_vs_fourier(seeds, comparison=cmp)
    ax = fig.axes[0]
    pts = [ln for ln in ax.get_lines() if ln.get_linestyle() == "None" and ln.get_marker() not in ("_", "|")]
    assert len(pts) == 8                                              # one marker per grid point
    e = np.asarray(cmp["rho_star_mean_e2e"].values, float)
    want = sorted(np.mean(e[idx]) for idx in F._cmp_points(cmp))
    np.testing.assert_allclose(sorted(float(ln.get_ydata()[0]) for ln in pts), want, rtol=1e-12)
    bars = [c for c in ax.containers if isinstance(c, ErrorbarContainer)]
    ses = sorted(_se(e[idx]) for idx in F._cmp_points(cmp) if idx.size >= 2)
    assert len(bars) == len(ses) == 7                                 # the point with one ok seed has none
    np.testing.assert_allclose(sorted(float(_half_lengths(b)[0]) for b in bars), ses, rtol=1e-9)
    assert not _errorbars(F.e2e_vs_fourier(one_seed))
