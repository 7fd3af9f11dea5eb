"""The B-WFS types report (ristretto_grid/analysis/lwe_sensors.py) on a fake store of
conf/grid/lwe_sensors.yaml with known statuses, times and rho_star (the numbers are not physics)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ristretto_grid.analysis import lwe as L
from ristretto_grid.analysis import lwe_sensors as LS
from ristretto_grid.analysis import study as ST
from ristretto_grid.analysis.testing import diverged, write_store
from ristretto_grid.grid.store import open_store

AXES = ["grid=lwe_sensors", "condition=p10,p90", "airmass=2.0", "seed=1,2"]


def _kind(cfg) -> str:
    b = cfg["xao"]["bwfs"]
    return b["type"] if b["type"] == "pyramid" else f"z{round(math.pi / b['phase_shift_rad'])}"


def _modify(point, rec):
    """p90 at 1 um: Zernike pi/8 diverges after the hand-over with the gate off (both seeds), the
    pyramid before it (seed 2, both gates); every other run is ok with rho_star = 1e-4 x seed and 2
    re-acquisitions, and hands over at 0.1 s except Zernike pi/10 at p90 with the gate on (never)."""
    cfg = point.config
    kind, p90, big = _kind(cfg), cfg["condition"]["name"] == "p90", cfg["lwe"]["amplitude_m"] == 1e-6
    gate_off = cfg["xao"]["bwfs"]["min_optical_gain"] == 0.0
    if p90 and big and ((kind == "z8" and gate_off) or (kind == "pyramid" and int(cfg["seed"]) == 2)):
        rec = diverged(point, rec)
        rec["t_end_s"] = 0.2 if kind == "z8" else 0.05
        return rec
    rec = rec.copy(deep=True)
    a = np.full(rec["rho_star"].shape, 1e-4 * int(cfg["seed"]))
    a[0] = 0.5
    rec["rho_star"] = (rec["rho_star"].dims, a)
    rec["n_relocks"] = 2.0
    rec["t_bwfs_switch_s"] = math.nan if (kind == "z10" and p90 and not gate_off) else 0.1
    return rec.drop_vars([v for v in ("rho_star_mean",) if v in rec])


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return write_store(tmp_path_factory.mktemp("sensors") / "s.zarr", AXES, modify=_modify)


def test_the_grid_is_the_issue_s_product():
    from ristretto_grid.grid.expand import expand
    plan = expand(["grid=lwe_sensors", "seed=1,2,3"])
    assert len(plan.points) == 4 * 5 * 2 * 2 * 2 * 3
    c = plan.points[0].config
    assert c["lwe"]["name"] == "cooling" and math.isinf(c["lwe"]["cooling_width_m"])
    assert c["lwe"]["temporal_order"] == 2 and c["xao"]["petal_modes"] == 3
    shifts = sorted({p.config["xao"]["bwfs"]["phase_shift_rad"] for p in plan.points
                     if p.config["xao"]["bwfs"]["type"] == "zernike"})
    assert shifts == pytest.approx([math.pi / 10, math.pi / 8, math.pi / 2])


def test_divergences_are_split_at_the_hand_over(store):
    ds = open_store(store)
    assert LS.is_sensors(ds) and ds.sizes["run"] == 64
    md = LS.divergence_summary(ds)
    # | B-WFS | gate | runs | ok | diverged | before | after | never handed over | relocks |
    assert "| Zernike π/8 | gate off | 8 | 6 | 2 | 0 | 2 | 0 | 2.00 ± 0.00 |" in md
    assert "| Zernike π/8 | gate 0.3 | 8 | 8 | 0 | 0 | 0 | 0 | 2.00 ± 0.00 |" in md
    assert "| pyramid | gate 0.3 | 8 | 7 | 1 | 1 | 0 | 0 |" in md
    assert "| pyramid | gate off | 8 | 7 | 1 | 1 | 0 | 0 |" in md
    assert "| Zernike π/10 | gate off | 8 | 8 | 0 | 0 | 0 | 0 |" in md
    assert "| Zernike π/10 | gate 0.3 | 8 | 8 | 0 | 0 | 0 | 4 |" in md
    pts = LS.divergence_points(ds)
    assert "| Zernike π/8 | gate off | 1 | 2 | 0 / 2 | 2 / 2 |" in pts
    assert "| pyramid | gate 0.3 | 1 | 2 | 0 / 2 | 0 / 2 (+1) |" in pts


def test_rho_star_is_the_mean_and_se_of_the_ok_seeds(store):
    md = LS.rho_points(open_store(store))
    # seeds 1, 2: 1e-4, 2e-4 -> mean 1.5e-4, SE 0.5e-4; the pyramid's p90 1 um point keeps seed 1 only
    assert "| Zernike π/2 | gate 0.3 | 0.3 | 2 | 1.50e-04 ± 5.0e-05 (2) | 1.50e-04 ± 5.0e-05 (2) |" in md
    assert "| pyramid | gate off | 1 | 2 | 1.50e-04 ± 5.0e-05 (2) | 1.00e-04 (1) |" in md
    assert "| Zernike π/8 | gate off | 1 | 2 | 1.50e-04 ± 5.0e-05 (2) | — |" in md


def test_lwe_report_and_study_report_draw_it(store, tmp_path):
    assert L.main([str(store), str(tmp_path / "out")]) == 0
    assert (tmp_path / "out" / "lwe_sensors.png").stat().st_size > 10_000
    assert "## Divergences per B-WFS type" in (tmp_path / "out" / "lwe_sensors.md").read_text()
    out = ST.study_report(open_store(store), tmp_path / "rep", fourier=False, store_path=str(store))
    md = (out / "report.md").read_text()
    assert "## B-WFS types under the low-wind effect (full runs)" in md
    assert (out / "figures" / "lwe_sensors.png").stat().st_size > 10_000
