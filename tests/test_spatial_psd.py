"""The residual-phase spatial PSD estimate (optics/spatial_psd.py) against von Karman theory."""
from __future__ import annotations

import numpy as np
import pytest

from fft_screens import fft_screens
from ristretto_grid.config import compose, resolve
from ristretto_grid.optics.atmosphere import Atmosphere, von_karman_psd, von_karman_structure_function
from ristretto_grid.optics.pupil import make_pupil
from ristretto_grid.optics.spatial_psd import SpatialPsd, azimuthal_average

OCTAVES = ((2, 4), (4, 8), (8, 16), (16, 20.01))     # cycles per pupil
ALL_OCTAVES = ((1, 2),) + OCTAVES


@pytest.fixture(scope="module")
def pupil():
    return make_pupil(96)


def _band_ratios(est, r0_m, L0_m, opd_per_phase_m=1.0, bands=OCTAVES):
    k, prof = azimuthal_average(est.mean_psd, est.k_cycles_per_pupil())
    theory = von_karman_psd(k / 8.0, r0_m, L0_m) * opd_per_phase_m ** 2
    return {b: float(np.mean((prof / theory)[(k >= b[0]) & (k < b[1])])) for b in bands}


def _expected_vk(est, r0_m, L0_m, opd_per_phase_m=1.0):
    """Azimuthal profile of the estimator's exact expected estimate of von Karman turbulence."""
    ex = est.expected(lambda ry, rx: von_karman_structure_function(np.hypot(ry, rx), r0_m, L0_m) * opd_per_phase_m ** 2)
    return azimuthal_average(ex, est.k_cycles_per_pupil())


def _band_means(k, a, b, bands):
    return {band: float(np.mean((a / b)[(k >= band[0]) & (k < band[1])])) for band in bands}


def test_expected_estimate_of_von_karman_is_the_theory_but_for_the_window_resolution(pupil):
    # the exact mean of the estimator on von Karman turbulence (r0 0.15 m, L0 20 m) against
    # 0.023 r0^-5/3 (f^2 + L0^-2)^-11/6: within 5 % from 2 to 20 cycles per pupil (measured
    # 0.994-1.032); 1-2 cycles per pupil is the taper's spectral resolution (~2 cycles), which
    # averages the k^-11/3 spectrum with its L0 roll-off: 0.787 (docs/findings/psf-psd.md)
    est = SpatialPsd(pupil)
    k, ex = _expected_vk(est, 0.15, 20.0)
    ratios = _band_means(k, ex, von_karman_psd(k / 8.0, 0.15, 20.0), ALL_OCTAVES)
    for band in OCTAVES:
        assert ratios[band] == pytest.approx(1.0, abs=0.05), band
    assert ratios[(1, 2)] == pytest.approx(0.787, abs=0.02)


def test_estimate_of_fft_screens_matches_its_expected_value_from_1_to_20_cycles(pupil):
    # the open-loop check, like with like: the estimate of 40 independent von Karman
    # screens (tests/fft_screens.py) against the theory through the estimator's window (its
    # exact expected value from the von Karman structure function), each octave of 1-20 cycles
    # per pupil within 10 % (measured 1.00-1.04)
    est = SpatialPsd(pupil)
    r0, L0 = 0.15, 20.0
    for s in fft_screens(96, 8.0, r0, L0, 20, np.random.default_rng(0), pad=8):
        est.add(s)
    k, ex = _expected_vk(est, r0, L0)
    _, prof = azimuthal_average(est.mean_psd, est.k_cycles_per_pupil())
    for band, ratio in _band_means(k, prof, ex, ALL_OCTAVES).items():
        assert ratio == pytest.approx(1.0, abs=0.10), band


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
    # the simulator's frozen-flow screens (all layers, 1600 nm row) against the expected
    # estimate: each octave of 4-20 cycles per pupil within 10 %. Below 4 cycles per pupil three
    # seeds scatter by ~10 % (32 seeds: 1.04 +- 0.05 in 1-2, 1.02 +- 0.03 in 2-4;
    # docs/findings/psf-psd.md)
    cfg = resolve(compose([])).config
    est = SpatialPsd(pupil)
    for seed in (1, 2, 3):
        atm = Atmosphere.from_config(cfg.atmosphere, cfg.condition, pupil, [1600e-9], 0.6, airmass=1.0,
                                     seed=seed, reference_wavelength_m=1600e-9)
        for t in np.arange(0.0, 0.6, 0.1):
            est.add(atm.opd_m(t)[0])
    k, ex = _expected_vk(est, atm.r0_m, atm.outer_scale_m, 500e-9 / (2 * np.pi))
    _, prof = azimuthal_average(est.mean_psd, est.k_cycles_per_pupil())
    for band, ratio in _band_means(k, prof, ex, OCTAVES[1:]).items():
        assert ratio == pytest.approx(1.0, abs=0.10), band
