"""Figures and per-run tables of a results store (ristretto_grid/analysis/figures.py, tables.py).

Stores come from the fake runner (ristretto_grid/grid/testing.py: plausible, NOT physics),
written in-process; the checks are on structure (panels, lines, gaps) and on the data drawn
and the reductions (outer-fiber means) against numpy on the stored arrays, not on labels,
ticks or colours.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from ristretto_grid import record as rrec
from ristretto_grid.analysis import figures as F
from ristretto_grid.analysis import tables as T
from ristretto_grid.analysis.testing import diverged, write_store
from ristretto_grid.cli import main
from ristretto_grid.grid.expand import expand
from ristretto_grid.grid.store import open_store

P90_D2 = lambda p: p.config["condition"]["name"] == "p90" and p.config["xao"]["delay_frames"] == 2   # noqa: E731


@pytest.fixture(scope="module")
def smoke_path(tmp_path_factory):
    """The smoke grid (one airmass, one rate: 2 conditions x 2 loop settings), p90/delay 2 diverged."""
    path = tmp_path_factory.mktemp("smoke") / "smoke.zarr"
    return write_store(path, ["grid=smoke"], modify=lambda p, r: diverged(p, r) if P90_D2(p) else r)


@pytest.fixture(scope="module")
def smoke(smoke_path):
    return open_store(smoke_path)


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """2 airmasses x 2 rates x 2 conditions x 2 loop settings (16 runs), p90/delay 2 diverged at airmass 2."""
    path = tmp_path_factory.mktemp("wide") / "wide.zarr"
    plan = expand(["grid=smoke", "airmass=1.0,2.0", "xao.rate_hz=2000.0,4000.0"])
    return open_store(write_store(path, plan=plan, modify=lambda p, r: diverged(p, r) if P90_D2(p) and
                                  p.config["airmass"] == 2.0 else r))


def _titled(fig):
    return [a for a in fig.axes if a.get_visible() and a.get_title()]


def test_runs_frame_reduces_over_outer_fibers_and_wavelengths(smoke):
    fr = T.runs_frame(smoke)
    assert len(fr) == 4 and list(fr.index) == T.str_values(smoke["run"].values)
    rs = np.asarray(smoke["rho_star"].values, float)            # (run, fiber, wavelength)
    ok = fr["status"].to_numpy() == "ok"
    np.testing.assert_allclose(fr["rho_star"].to_numpy()[ok], rs[ok, 1:, :].mean(axis=(1, 2)), rtol=1e-12)
    # the record's own rho_star_mean is the same reduction (record.make_record)
    np.testing.assert_allclose(fr["rho_star"].to_numpy()[ok], smoke["rho_star_mean"].values[ok], rtol=1e-12)
    k730 = int(np.argmin(np.abs(smoke["wavelength"].values - 730e-9)))
    np.testing.assert_allclose(fr["strehl_730"].to_numpy()[ok], smoke["strehl"].values[ok, k730])
    t = [rrec.relative_integration_time(a, b) for a, b in zip(fr["rho_star"][ok], fr["rho_planet"][ok])]
    np.testing.assert_allclose(fr["t_rel"].to_numpy()[ok], t, rtol=1e-12)
    assert np.isnan(fr.loc[~ok, ["rho_star", "rho_planet", "t_rel"]].to_numpy()).all()
    assert list(fr.loc[~ok, "status"]) == ["diverged"]
    # lines of a figure: condition/wind go with the seeing, the zipped gain with the delay
    assert T.line_keys(fr, "seeing_arcsec", "airmass") == ["delay_frames", "gain"]


def test_select_run_by_id_prefix_and_by_coordinates(smoke):
    ids = T.str_values(smoke["run"].values)
    assert T.select_run(smoke, ids[2][:6]) == ids[2]
    fr = T.runs_frame(smoke)
    got = T.select_run(smoke, sel={"condition": "p90", "delay_frames": "1"})
    assert fr.loc[got, "condition"] == "p90" and fr.loc[got, "delay_frames"] == 1
    assert fr.loc[T.select_run(smoke), "status"] == "ok"
    with pytest.raises(ValueError, match="no run matches"):
        T.select_run(smoke, sel={"condition": "p50"})
    with pytest.raises(ValueError, match="no run coordinate"):
        T.select_run(smoke, sel={"colour": "red"})
    assert T.parse_sel(["condition=p90,airmass=1.0"]) == {"condition": "p90", "airmass": "1.0"}


def test_rho_star_vs_seeing_one_panel_per_airmass_lines_gaps_requirement(smoke, wide):
    fig = F.rho_star_vs_seeing(smoke)
    axes = _titled(fig)
    assert len(axes) == 1                                                # smoke: one airmass
    ax = axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}
    assert "requirement 1e-4" in lines and np.allclose(lines["requirement 1e-4"].get_ydata(), 1e-4)
    assert {"delay 1, gain 1", "delay 2, gain 0.4"} <= set(lines)
    y = np.asarray(lines["delay 2, gain 0.4"].get_ydata(), float)
    assert np.isfinite(y[0]) and np.isnan(y[1])                          # p90 diverged: a gap
    fig = F.rho_star_vs_seeing(wide)
    axes = _titled(fig)
    assert len(axes) == 2                                                # one panel per airmass
    data = [ln for ln in axes[0].get_lines() if not ln.get_label().startswith(("_", "requirement"))]
    # 2 rates x 2 delays (gain zipped with the delay), one value per seeing
    assert len(data) == 4 and all(len(ln.get_ydata()) == 2 for ln in data)


def test_the_other_figures_have_their_panels(smoke, wide):
    fig = F.planet_vs_strehl(smoke)
    (ax,) = _titled(fig)
    assert any(np.allclose(ln.get_ydata(), 0.5) for ln in ax.get_lines())      # requirement
    assert sum(1 for ln in ax.get_lines() if ln.get_label().endswith(" nm")) == smoke.sizes["wavelength"]
    run = T.select_run(smoke)
    fig = F.point_couplings(smoke, run)
    a1, a2 = _titled(fig)
    assert sum(1 for ln in a1.get_lines() if ln.get_label().startswith("fiber")) == 6
    fig = F.integration_time_map(wide)
    axes = _titled(fig)
    assert len(axes) == 2                                                  # one map per airmass
    (mesh,) = axes[0].collections
    assert np.shape(mesh.get_array()) == (4, 2)                            # loop settings x seeings
    cells = {t.get_text() for t in axes[1].texts}
    assert "div" in cells                                                  # the diverged runs say so
    fig = F.psf(smoke, run)
    assert len(_titled(fig)) == 2                                          # image and profile
    fig = F.e2e_vs_fourier(smoke)
    assert len(_titled(fig)) == 3


def test_a_store_of_failed_runs_still_plots(tmp_path):
    ds = open_store(write_store(tmp_path / "dead.zarr", ["grid=smoke"], modify=diverged))
    out = F.make_figures(ds, tmp_path / "figs")
    assert out["e2e_vs_fourier"] == "skipped: no ok end-to-end run"
    assert out["psf_730"] == "skipped: the store has no psf_730"         # no record ever had one
    for name in ("rho_star_vs_seeing", "rho_planet_vs_strehl", "point_couplings", "integration_time_map"):
        assert (tmp_path / "figs" / f"{name}.png").stat().st_size > 1000, name
    ax = _titled(F.rho_star_vs_seeing(ds))[0]
    assert any("no ok run" in t.get_text() for t in ax.texts)


def test_plot_command_writes_the_pngs(smoke_path, tmp_path, capsys):
    store = smoke_path
    out = tmp_path / "png"
    assert main(["plot", str(store), "--out", str(out), "--sel", "condition=p90", "--no-fourier"]) == 0
    assert sorted(p.name for p in out.glob("*.png")) == sorted(f"{n}.png" for n in F.FIGURES if n != "e2e_vs_fourier")
    assert "skipped: --no-fourier" in capsys.readouterr().out
    assert main(["plot", str(store), "--out", str(out), "--sel", "condition=p50"]) == 2
    assert main(["plot", str(tmp_path / "nope.zarr")]) == 2


# --------------------------------------------------------------------------- shared limits, readable log axes, colour bars
def test_rho_star_panels_share_their_y_limits(wide):
    fig = F.rho_star_vs_seeing(wide)
    axes = [ax for ax in fig.axes if ax.get_title().startswith("airmass")]
    assert len(axes) == 2 and axes[0].get_ylim() == axes[1].get_ylim()


def test_log_axis_ticks_are_readable(smoke):
    # a log axis over any span keeps at least two labelled ticks inside its limits, each
    # with a value of its own (no two ticks print the same number)
    from matplotlib.figure import Figure

    for lo, hi in ((2e-5, 3e-4), (1e-6, 1e-2), (0.15, 0.9)):
        ax = Figure().subplots()
        ax.plot([lo, hi], [lo, hi])
        ax.set_yscale("log")
        ax.set_ylim(lo, hi)
        F._log_ticks(ax, "y")
        fig = ax.figure
        fig.canvas.draw() if hasattr(fig.canvas, "draw") else None
        labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text() and lo <= t.get_position()[1] <= hi]
        assert len(labels) >= 2 and len(set(labels)) == len(labels), (lo, hi, labels)


def test_integration_time_colour_bar_spans_only_the_data(wide):
    fig = F.integration_time_map(wide)
    cbar = fig.axes[-1]
    t = np.asarray(T.runs_frame(wide)["t_rel"], float)
    t = t[np.isfinite(t) & (t > 0)]
    lo, hi = cbar.get_ylim()
    assert lo >= min(t.min(), 1.0) / 1.2 and hi <= max(t.max(), 1.0) * 1.2, (lo, hi, t.min(), t.max())


def test_e2e_vs_fourier_points_are_the_grid_points_each_in_a_style_of_its_own(wide):
    import xarray as xr

    ok = np.flatnonzero(np.asarray(T.str_values(wide["status"].values)) == rrec.STATUS_OK)
    sub = wide.isel(run=ok)
    n, nw = sub.sizes["run"], sub.sizes["wavelength"]
    rng = np.random.default_rng(0)
    cmp = xr.Dataset(coords={c: sub[c] for c in ("run", "condition", "airmass", "rate_hz", "delay_frames", "gain")})
    for q, shape in (("rho_star_mean", (n,)), ("strehl", (n, nw)), ("wfe_nm", (n,))):
        dims = ("run",) if len(shape) == 1 else ("run", "wavelength")
        v = rng.uniform(1e-5, 3e-4, shape) if q == "rho_star_mean" else rng.uniform(0.2, 0.9, shape) * 100
        cmp[f"{q}_e2e"] = (dims, v)
        cmp[f"{q}_fourier"] = (dims, v * 1.1)
    fig = F.e2e_vs_fourier(sub, comparison=cmp)
    ax = fig.axes[0]
    pts = [ln for ln in ax.get_lines() if ln.get_linestyle() == "None"]
    # one point per grid point (one seed each) at (Fourier, end-to-end)
    v = np.asarray(cmp["rho_star_mean_e2e"].values, float)
    xy = sorted((float(ln.get_xdata()[0]), float(ln.get_ydata()[0])) for ln in pts)
    np.testing.assert_allclose(xy, sorted(zip(v * 1.1, v)), rtol=1e-12)
    # colour x marker x size tell the condition, loop setting and airmass apart: each point
    # can be traced to its grid point
    style = lambda ln: (str(ln.get_color()), ln.get_marker(), ln.get_markersize())   # noqa: E731
    assert len({style(ln) for ln in pts}) == len(pts) == n
