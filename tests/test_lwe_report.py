"""The LWE comparison: ristretto_grid/analysis/lwe.py on fake stores of the LWE
grids with known rho_star and injected divergences (the numbers are not physics)."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from ristretto_grid import record as rrec
from ristretto_grid.analysis import lwe as L
from ristretto_grid.analysis.testing import diverged, write_store
from ristretto_grid.grid.store import open_store

LWE = {"disabled": 1.0, "petal": 3.0, "cooling": 2.0}
RATE = {2000.0: 1.5, 4000.0: 1.0}
BWFS = {"Zernike π/8": 1.0, "Zernike π/2": 1.2, "pyramid": 0.8}
PANEL = {"p10": 1.0, "p50": 2.0, L.NO_ATMOSPHERE: 0.1}


def _kind(cfg):
    b = cfg["xao"]["bwfs"]
    return "pyramid" if b["type"] == "pyramid" else ("Zernike π/8" if b["phase_shift_rad"] < 1 else "Zernike π/2")


def _panel(cfg):
    return cfg["condition"]["name"] if cfg["atmosphere"]["enabled"] else L.NO_ATMOSPHERE


def _v0(cfg, extra=1.0):
    """The injected outer-fiber rho_star of seed 1 (seed s: x (1 + 0.25 (s - 1)))."""
    return 1e-4 * LWE[cfg["lwe"]["name"]] * RATE[cfg["xao"]["rate_hz"]] * BWFS[_kind(cfg)] * PANEL[_panel(cfg)] * extra


def _is(cfg, lwe, panel, rate, kind):
    return (cfg["lwe"]["name"], _panel(cfg), cfg["xao"]["rate_hz"], _kind(cfg)) == (lwe, panel, rate, kind)


DIV_ONE = ("petal", "p50", 4000.0, "pyramid")              # seed 2 diverged
DIV_ALL = ("cooling", L.NO_ATMOSPHERE, 2000.0, "Zernike π/2")  # both seeds diverged
FAIL_ONE = ("disabled", "p10", 2000.0, "Zernike π/8")      # seed 1 failed (not a divergence)


def _modify(point, rec):
    cfg = point.config
    seed = int(cfg["seed"])
    if (_is(cfg, *DIV_ONE) and seed == 2) or _is(cfg, *DIV_ALL):
        return diverged(point, rec)
    if _is(cfg, *FAIL_ONE) and seed == 1:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return rrec.failed_record(rrec.STATUS_FAILED, "injected", [float(w) for w in cfg["piaan"]["wavelengths_m"]])
    rec = rec.copy(deep=True)
    a = np.full(rec["rho_star"].shape, _v0(cfg) * (1 + 0.25 * (seed - 1)))
    a[0] = 0.5                                                  # the central fiber is not averaged
    rec["rho_star"] = (rec["rho_star"].dims, a)
    return rec


@pytest.fixture(scope="module")
def lwe_store(tmp_path_factory):
    return write_store(tmp_path_factory.mktemp("lwe") / "lwe.zarr", ["grid=lwe", "seed=1,2"], modify=_modify)


def test_cells_are_mean_and_standard_error_over_the_seeds(lwe_store):
    ds = open_store(lwe_store)
    assert ds.sizes["run"] == 108
    points = L.lwe_points(ds)
    assert len(points) == 18                                   # 3 panels x 2 rates x 3 B-WFS
    assert {p.panel for p in points} == {"p10", "p50", L.NO_ATMOSPHERE}
    assert {p.variant for p in points} == set(BWFS)            # modes and gate do not vary here
    seen = 0
    for p in points:
        assert set(p.cells) == set(LWE)
        for mode, c in p.cells.items():
            key = (mode, p.panel, p.rate_hz, p.bwfs_type)
            v0 = 1e-4 * LWE[mode] * RATE[p.rate_hz] * BWFS[p.bwfs_type] * PANEL[p.panel]
            assert c.n_runs == 2 and c.seeds == [1, 2], key
            if key == DIV_ALL:
                assert (c.n_ok, c.n_diverged) == (0, 2) and math.isnan(c.mean) and math.isnan(c.se)
            elif key in (DIV_ONE, FAIL_ONE):
                seed_ok = 1 if key == DIV_ONE else 2
                assert c.n_ok == 1 and c.n_diverged == (1 if key == DIV_ONE else 0)
                assert c.mean == pytest.approx(v0 * (1 + 0.25 * (seed_ok - 1)), rel=1e-12) and math.isnan(c.se)
            else:
                # [v0, 1.25 v0]: mean 1.125 v0; sample std (ddof=1) 0.25 v0 / sqrt 2, SE = that / sqrt 2
                assert (c.n_ok, c.n_diverged) == (2, 0)
                assert c.mean == pytest.approx(1.125 * v0, rel=1e-12)
                assert c.se == pytest.approx(0.125 * v0, rel=1e-12)
                seen += 1
    assert seen == 18 * 3 - 3


def test_lwe_table_numbers_and_divergence_counts(lwe_store):
    ds = open_store(lwe_store)
    t = L.lwe_table(ds)
    lines = t.splitlines()
    head = next(ln for ln in lines if ln.startswith("| condition"))
    assert head == ("| condition | rate [kHz] | B-WFS | rho_star, LWE off | rho_star, petal | "
                    "rho_star, local cooling | diverged |")
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines if ln.startswith("|")]
    rows = {tuple(c[:3]): c[3:] for c in cells if c[0] in PANEL}
    assert len(rows) == 18

    def cell(v0):
        return f"{1.125 * v0:.3e} ± {0.125 * v0:.2e} (2/2)"

    v = 1e-4 * 1.2 * 2.0                                       # p50, 4 kHz, Zernike pi/2
    assert rows[("p50", "4", "Zernike π/2")] == [cell(v * 1.0), cell(v * 3.0), cell(v * 2.0), "0"]
    assert rows[("p50", "4", "Zernike π/2")][0] == "2.700e-04 ± 3.00e-05 (2/2)"
    v = 1e-4 * 0.8 * 2.0                                       # DIV_ONE: petal seed 1 only
    assert rows[("p50", "4", "pyramid")] == [cell(v), f"{3 * v:.3e} (1/2)", cell(2 * v), "1"]
    v = 1e-4 * 1.2 * 0.1 * 1.5                                 # DIV_ALL: no ok cooling run
    assert rows[(L.NO_ATMOSPHERE, "2", "Zernike π/2")] == [cell(v), cell(3 * v), "- (0/2)", "2"]
    v = 1e-4 * 1.0 * 1.0 * 1.5                                 # FAIL_ONE: seed 2 only, not diverged
    assert rows[("p10", "2", "Zernike π/8")] == [f"{1.25 * v:.3e} (1/2)", cell(3 * v), cell(2 * v), "0"]
    # panel order: by seeing, the no-atmosphere panel last
    order = [k[0] for k in rows]
    assert order == ["p10"] * 6 + ["p50"] * 6 + [L.NO_ATMOSPHERE] * 6
    # per B-WFS type and gate (0.3 everywhere in this grid): 36 runs each
    counts = L.divergence_counts(ds)
    assert counts == {("Zernike π/2", 0.3): {"runs": 36, "ok": 34, "diverged": 2, "failed": 0},
                      ("Zernike π/8", 0.3): {"runs": 36, "ok": 35, "diverged": 0, "failed": 1},
                      ("pyramid", 0.3): {"runs": 36, "ok": 35, "diverged": 1, "failed": 0}}
    assert "| Zernike π/2 | gate 0.3 | 36 | 34 | 2 | 0 |" in lines
    assert "| pyramid | gate 0.3 | 36 | 35 | 1 | 0 |" in lines


def test_lwe_figure_panels_and_divergence_marks(lwe_store):
    import matplotlib.pyplot as plt

    ds = open_store(lwe_store)
    fig = L.lwe_figure(ds)
    axes = fig.axes                            # p10, p50, no atmosphere
    assert len(axes) == 3
    crosses = [[ln for ln in a.get_lines() if ln.get_marker() == "x"] for a in axes]
    assert [len(c) for c in crosses] == [0, 1, 1]
    # the pyramid petal cross at its seed-1 mean; the all-diverged one at the top of its panel
    (one,) = crosses[1]
    assert float(one.get_ydata()[0]) == pytest.approx(3 * 1e-4 * 0.8 * 2.0, rel=1e-12)
    assert float(one.get_xdata()[0]) == pytest.approx(4.0, abs=0.7)
    (top,) = crosses[2]
    assert float(top.get_ydata()[0]) == 0.96 and float(top.get_xdata()[0]) == pytest.approx(2.0, abs=0.7)
    # one errorbar marker per cell with an ok run: p50 has 18 cells, each with one
    # (the cells of a rate are spread over 0.7 x the rate spacing)
    markers = [ln for ln in axes[1].get_lines() if ln.get_marker() in L._MARKERS[:3]]
    assert len(markers) == 18 and {ln.get_marker() for ln in markers} == set(L._MARKERS[:3])
    plt.close(fig)


def test_bwfs_variants_store_labels_and_gate_counts(tmp_path):
    """lwe_bwfs grid: lwe is not a coordinate (read from the stored configs: petal); the variants carry
    the modes and the gate; gate-off divergences counted per type and gate."""
    def modify(point, rec):
        b = point.config["xao"]["bwfs"]
        if b["min_optical_gain"] == 0.0 and (b["type"] == "zernike" and b["phase_shift_rad"] < 1
                                              or point.config["seed"] == 1 and b["last_mode"] == 100):
            return diverged(point, rec)
        return rec

    ds = open_store(write_store(tmp_path / "b.zarr", ["grid=lwe_bwfs", "seed=1,2"], modify=modify))
    assert "lwe" not in ds.coords
    points = L.lwe_points(ds)
    assert len(points) == 12 and all(set(p.cells) == {"petal"} for p in points)
    assert {p.variant for p in points} == {f"{k}, modes 1-{m}, {g}" for k in BWFS for m in (50, 100)
                                           for g in ("gate 0.3", "gate off")}
    counts = L.divergence_counts(ds)
    # Zernike pi/8 gate off: all 4 runs (2 mode settings x 2 seeds); the others: seed 1 at 100 modes
    assert counts[("Zernike π/8", 0.0)] == {"runs": 4, "ok": 0, "diverged": 4, "failed": 0}
    assert counts[("Zernike π/2", 0.0)] == {"runs": 4, "ok": 3, "diverged": 1, "failed": 0}
    assert counts[("pyramid", 0.0)] == {"runs": 4, "ok": 3, "diverged": 1, "failed": 0}
    assert all(counts[(k, 0.3)] == {"runs": 4, "ok": 4, "diverged": 0, "failed": 0} for k in BWFS)
    t = L.lwe_table(ds)
    assert "| Zernike π/8 | gate off | 4 | 0 | 4 | 0 |" in t
    assert "| p50 | 2 | Zernike π/8, modes 1-100, gate off | - (0/2) | 2 |" in t


def test_lwe_report_writes_png_and_markdown(lwe_store, tmp_path):
    out = tmp_path / "rep"
    assert L.main([str(lwe_store), str(out)]) == 0
    assert (out / "lwe.png").stat().st_size > 10_000
    md = (out / "lwe.md").read_text()
    assert "(lwe.png)" in md and "| pyramid | gate 0.3 | 36 | 35 | 1 | 0 |" in md
    assert "108 runs (3 diverged, 1 failed, 104 ok)" in md
    assert L.main([str(tmp_path / "missing.zarr")]) == 2
