"""The science focal plane (optics/coronagraph.py): geometry, perfect coronagraph, speckles."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import SCIENCE_WAVELENGTHS_M
from ristretto_grid.optics.coronagraph import FocalPlane, azimuthal_profile, radial_bins
from ristretto_grid.optics.pupil import make_pupil


@pytest.fixture(scope="module")
def pupil():
    return make_pupil(96)


@pytest.fixture(scope="module")
def focal(pupil):
    return FocalPlane(pupil, SCIENCE_WAVELENGTHS_M)


def test_grid_reaches_30_lod_at_840nm_and_nyquist_at_620nm(focal):
    edge_lod_840 = focal.axis_lod0[-1] * 730e-9 / 840e-9
    assert edge_lod_840 >= 30.0
    assert focal.pixel_lod0 <= 0.5 * 620e-9 / 730e-9
    assert focal.axis_lod0[focal.n_focal // 2] == 0.0          # a pixel on the star
    # lambda0/D = 730 nm / 8 m = 18.82 mas
    assert focal.axis_mas[1] - focal.axis_mas[0] == pytest.approx(0.4 * 18.822, rel=1e-3)


@pytest.mark.parametrize("piston_rad", [0.0, 1.3])
def test_flat_wavefront_leaves_nothing_through_the_coronagraph(focal, pupil, piston_rad):
    # <= 1e-10 of the unaberrated peak everywhere, every wavelength, with the spiders
    ph = np.full(pupil.n_px ** 2, piston_rad)
    for i in range(focal.n_wavelengths):
        for psf, coro in (focal.images(i, ph), focal.images_fast(i, ph)):
            assert psf.max() == pytest.approx(1.0, rel=1e-5)
            assert coro.max() <= 1e-10


def test_fast_images_are_the_mft_images(focal, pupil):
    ph = np.random.default_rng(0).normal(0.0, 0.3, pupil.n_px ** 2)
    for i in (0, focal.n_wavelengths - 1):
        (p, c), (pf, cf) = focal.images(i, ph), focal.images_fast(i, ph)
        assert np.abs(pf - p).max() < 1e-5 * p.max()
        assert np.abs(cf - c).max() < 1e-4 * c.max()


@pytest.mark.parametrize("wavelength_m,f_cycles", [(620e-9, 6), (730e-9, 12), (840e-9, 18)])
def test_sinusoidal_ripple_gives_two_speckles_of_contrast_pi_a_over_lambda_squared(pupil, wavelength_m, f_cycles):
    # OPD a cos(2 pi f x / D): speckles at +-f lambda/D of contrast (pi a / lambda)^2, within 5 %
    a_m = 3e-9
    fp = FocalPlane(pupil, [wavelength_m], lambda0_m=wavelength_m, pixel_lod0=0.5, half_width_lod0=22.0)
    x = np.asarray(pupil.grid.x)
    ph = 2 * np.pi / wavelength_m * a_m * np.cos(2 * np.pi * f_cycles * x / pupil.diameter_m)
    expected = (np.pi * a_m / wavelength_m) ** 2
    c0 = fp.n_focal // 2
    for _, coro in (fp.images(0, ph), fp.images_fast(0, ph)):
        for j in (c0 - 2 * f_cycles, c0 + 2 * f_cycles):
            assert coro[c0, j] == pytest.approx(expected, rel=0.05)
        # and nothing comparable elsewhere (the coronagraph removed the star)
        assert coro[c0, c0] < 1e-3 * expected


def test_azimuthal_profile_of_a_radial_image(focal):
    r = focal.separation_lod0()
    centres, idx = radial_bins(r, 0.5, 30.0)
    mean, std, mx = azimuthal_profile(r, idx, len(centres))
    assert centres[4] == 2.0
    assert np.allclose(mean[2:], centres[2:], atol=0.05)     # annulus mean radius = its centre (0.4 px)
    assert np.all(std[1:] <= 0.5 / np.sqrt(12) + 0.02)         # uniform within +-0.25
    assert np.all(mx[1:] <= centres[1:] + 0.25)


def test_focal_plane_accumulator_takes_the_wavelengths_in_turn(focal, pupil):
    # one wavelength per sample, in turn, on the stride; a flat residual leaves no contrast
    from types import SimpleNamespace

    from ristretto_grid.control.accumulators import FocalPlaneAccumulator, Frame
    from ristretto_grid.instrument import WavelengthRows

    rows = WavelengthRows.for_wavelengths(1600e-9, 925e-9, SCIENCE_WAVELENGTHS_M)
    acc = FocalPlaneAccumulator(SimpleNamespace(focal=focal, rows=rows), every=3)
    res = np.zeros((rows.n, pupil.n_px ** 2), dtype=np.float32)
    n_sci = rows.n_science
    for k in range(3 * 2 * n_sci):
        assert acc.wants_science(k, True) == (k % 3 == 0)
        acc.add(Frame(k, k * 1e-3, res, res, 0.0, 0, True))
    assert list(acc.n) == [2] * n_sci
    out = acc.result()
    assert out["psf"].shape == (n_sci,) + focal.shape and out["psf"].dtype == np.float32
    assert np.allclose(out["psf"].max(axis=(1, 2)), 1.0, rtol=1e-5)
    assert out["psf_coronagraph"].max() <= 1e-10
    assert out["contrast_mean"].shape == out["contrast_max"].shape == (n_sci, len(out["_separation_lod0"]))
    assert out["contrast_2lod"] <= 1e-10


def test_temporal_psd_of_a_sinusoid_peaks_at_its_frequency():
    # a 250 Hz sinusoid of amplitude a in mode 3: the Welch PSD integrates to a^2 / 2 in bin 1-10
    from types import SimpleNamespace

    from ristretto_grid.control.accumulators import TemporalPsdAccumulator

    rate, a, f0 = 4000.0, 2e-9, 250.0
    acc = TemporalPsdAccumulator(20, rate, segment=128)
    m = np.zeros(20)
    for k in range(128 * 8):
        m[2] = a * np.sin(2 * np.pi * f0 * k / rate)
        acc.add(SimpleNamespace(averaging=True), m)
    out = acc.result()
    f = acc.frequencies_hz()
    psd = out["temporal_psd"][0] * 10                   # bin 1-10 averages 10 modes, one of them on
    assert f[np.argmax(psd)] == pytest.approx(f0)
    assert np.sum(psd) * (f[1] - f[0]) == pytest.approx(a * a / 2, rel=0.05)
    e2 = acc.rejection2(np.full(20, 0.5), 2, 0.0)
    assert e2.shape == out["temporal_psd"].shape and e2[0, 0] == 0.0
