"""The LWE scan report (ristretto_grid/analysis/lwe_scan.py) on a fake store of
conf/grid/lwe_scan_quick.yaml with known rho_star and floors (the numbers are not physics)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ristretto_grid.analysis import lwe as L
from ristretto_grid.analysis import lwe_scan as S
from ristretto_grid.analysis.testing import diverged, write_store
from ristretto_grid.grid.store import open_store


def _values(cfg):
    """(rho_star, floor) of seed 1; seed s: x (1 + 0.5 (s - 1)) for rho_star, the floor seed-free."""
    a, w, p = cfg["lwe"]["amplitude_m"], cfg["lwe"]["cooling_width_m"], cfg["xao"]["petal_modes"]
    floor = 1e-5 * (1 + a / 1e-7) * (2.0 if math.isinf(w) else 1.0 + w)
    return floor * (1.2 if p else 3.0), floor


def _modify(point, rec):
    cfg = point.config
    if cfg["lwe"]["amplitude_m"] == 1e-6 and math.isinf(cfg["lwe"]["cooling_width_m"]) and \
            cfg["xao"]["petal_modes"] == 0 and int(cfg["seed"]) == 2:
        return diverged(point, rec)
    rho, floor = _values(cfg)
    rec = rec.copy(deep=True)
    a = np.full(rec["rho_star"].shape, rho * (1 + 0.5 * (int(cfg["seed"]) - 1)))
    a[0] = 0.5
    rec["rho_star"] = (rec["rho_star"].dims, a)
    f = np.full(rec["rho_star"].shape, floor)
    f[0] = 0.5
    rec["rho_star_lwe_fit"] = (rec["rho_star"].dims, f)
    return rec.drop_vars([v for v in ("rho_star_mean",) if v in rec])


@pytest.fixture(scope="module")
def scan_store(tmp_path_factory):
    return write_store(tmp_path_factory.mktemp("scan") / "scan.zarr", ["grid=lwe_scan_quick", "seed=1,2"],
                       modify=_modify)


def test_scan_cells_mean_se_floor_and_ratio(scan_store):
    ds = open_store(scan_store)
    assert S.is_scan(ds) and ds.sizes["run"] == 64
    cells = S.scan_cells(ds)
    assert len(cells) == 32
    assert {c.panel for c in cells} == {"no atmosphere, petal modes 0, fixed gains",
                                        "no atmosphere, petal modes 3, fixed gains"}
    for c in cells:
        cfg = {"lwe": {"amplitude_m": c.amplitude_m, "cooling_width_m": c.width_m},
               "xao": {"petal_modes": 3 if "modes 3" in c.panel else 0}}
        rho, floor = _values(cfg)
        assert c.floor[0] == pytest.approx(floor, rel=1e-9)
        if c.n_diverged:
            assert (c.rho[2], c.n_diverged) == (1, 1) and c.rho[0] == pytest.approx(rho, rel=1e-9)
            continue
        # [rho, 1.5 rho]: mean 1.25 rho, SE = std(ddof=1) / sqrt(2) = 0.25 rho
        assert c.rho[0] == pytest.approx(1.25 * rho, rel=1e-9) and c.rho[1] == pytest.approx(0.25 * rho, rel=1e-9)
        assert c.ratio == pytest.approx(1.25 * rho / floor, rel=1e-9)
    assert sum(c.n_diverged for c in cells) == 1


def test_scan_report_writes_figure_and_table(scan_store, tmp_path):
    assert L.main([str(scan_store), str(tmp_path / "out")]) == 0
    md = (tmp_path / "out" / "lwe_scan.md").read_text()
    assert (tmp_path / "out" / "lwe_scan.png").stat().st_size > 10_000
    assert "| no atmosphere, petal modes 3, fixed gains | petal piston (inf) | 1 |" in md
    assert md.count("\n| no atmosphere") == 32


def test_the_study_report_draws_the_scan(scan_store, tmp_path):
    from ristretto_grid.analysis import study as ST
    out = ST.study_report(open_store(scan_store), tmp_path / "rep", fourier=False, store_path=str(scan_store))
    md = (out / "report.md").read_text()
    assert "## Low-wind-effect scan (full runs)" in md and (out / "figures" / "lwe_scan.png").stat().st_size > 10_000
    assert "| no atmosphere, petal modes 3, fixed gains | petal piston (inf) | 1 |" in md
