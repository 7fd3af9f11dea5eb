"""The default R-WFS hand-over gate (``xao.rwfs_min_optical_gain=0.71``) on real turbulence: at
p90 / airmass 2 (unmodulated optical gain 0.64-0.65 at quick, where the unmodulated pyramid loses
its lock) the loop stays on the modulated pyramid and does not re-acquire; at p90 / airmass 1
(optical gain 0.76-0.78) it hands over at the first check, at the end of the bootstrap
(docs/findings/rwfs-lock.md)."""
from __future__ import annotations

import pytest

from ristretto_grid.config import compose
from ristretto_grid.simulate import simulate

DURATION_S = 0.15
SHORT = ["fidelity=quick", f"duration_s={DURATION_S}", "piaan.enabled=false", "seed=1"]


def test_the_default_gate_is_the_measured_margin():
    assert compose([]).xao.rwfs_min_optical_gain == 0.71


@pytest.mark.parametrize("airmass, stays_modulated", [(2.0, True), (1.0, False)])
def test_p90_stays_modulated_at_airmass_2_only(airmass, stays_modulated):
    rec = simulate(compose(SHORT + ["condition=p90", f"airmass={airmass}"]))
    assert str(rec["status"].values) == "ok", str(rec["reason"].values)
    frac, relocks = float(rec["rwfs_modulated_fraction"]), float(rec["n_relocks"])
    assert relocks == 0
    if stays_modulated:
        assert frac == 1.0
    else:                                   # handed over at the end of the 0.03 s bootstrap
        assert frac == pytest.approx(0.03 / DURATION_S, abs=0.01)
