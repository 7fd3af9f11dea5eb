"""The residual-phase spatial PSD estimate (optics/spatial_psd.py) against von Karman theory."""
from __future__ import annotations

import numpy as np
import pytest

from fft_screens import fft_screens
from ristretto_grid.config import compose, resolve
from ristretto_grid.optics.atmosphere import Atmosphere, von_karman_psd
from ristretto_grid.optics.pupil import make_pupil
from ristretto_grid.optics.spatial_psd import SpatialPsd, azimuthal_average

OCTAVES = ((2, 4), (4, 8), (8, 16), (16, 20.01))     # cycles per pupil


@pytest.fixture(scope="module")
def pupil():
    return make_pupil(96)


def _band_ratios(est, r0_m, L0_m, opd_per_phase_m=1.0, bands=OCTAVES):
    k, prof = azimuthal_average(est.mean_psd, est.k_cycles_per_pupil())
    theory = von_karman_psd(k / 8.0, r0_m, L0_m) * opd_per_phase_m ** 2
    return {b: float(np.mean((prof / theory)[(k >= b[0]) & (k < b[1])])) for b in bands}


def test_parseval_the_psd_integrates_to_the_mean_square_gradient_power(pupil):
    # a pure sinusoid a cos(2 pi f x / D): its power a^2/2 lands in the +-f bins
    est = SpatialPsd(pupil)
    x = np.asarray(pupil.grid.x)
    a, f = 10e-9, 8
    est.add(a * np.cos(2 * np.pi * f * x / pupil.diameter_m))
    kc = est.k_cycles_per_pupil()
    near = np.abs(kc - f) < 1.6
    power = float(np.sum(est.mean_psd[near]) * est.dk ** 2)
    assert power == pytest.approx(a * a / 2, rel=0.05)


def test_estimate_of_independent_fft_screens_matches_von_karman(pupil):
    # screens of another generator (tests/fft_screens.py): each octave of 2-20 cycles per pupil
    # within 10 % of 0.023 r0^-5/3 (f^2 + L0^-2)^-11/6
    est = SpatialPsd(pupil)
    r0, L0 = 0.15, 20.0
    for s in fft_screens(96, 8.0, r0, L0, 20, np.random.default_rng(0), pad=8):
        est.add(s)
    for band, ratio in _band_ratios(est, r0, L0).items():
        assert ratio == pytest.approx(1.0, abs=0.10), band


def test_open_loop_screens_of_the_simulator_match_von_karman(pupil):
    # the simulator's frozen-flow screens (all layers, 1600 nm row): each octave of 4-20 cycles
    # per pupil within 10 % (docs/findings/psf-psd.md)
    cfg = resolve(compose([])).config
    est = SpatialPsd(pupil)
    for seed in (1, 2, 3):
        atm = Atmosphere.from_config(cfg.atmosphere, cfg.condition, pupil, [1600e-9], 0.6, airmass=1.0,
                                     seed=seed, reference_wavelength_m=1600e-9)
        for t in np.arange(0.0, 0.6, 0.1):
            est.add(atm.opd_m(t)[0])
    ratios = _band_ratios(est, atm.r0_m, atm.outer_scale_m, 500e-9 / (2 * np.pi), OCTAVES[1:])
    for band, ratio in ratios.items():
        assert ratio == pytest.approx(1.0, abs=0.10), band
