"""Wavefront sensors (pyramid, Zernike) and their detector, against theory (SPEC section 3, 9).

Small samplings (32-48 px pupils) keep the whole file fast.
"""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from ristretto_grid.optics.pupil import make_circular_pupil, make_pupil
from ristretto_grid.wfs.detector import Detector
from ristretto_grid.wfs.pyramid import PyramidWFS, pyramid_geometry
from ristretto_grid.wfs.zernike import ZernikeWFS, clear_pupil_b0

LAM_R = 1600e-9
LAM_B = 925e-9


# --------------------------------------------------------------------------- helpers
def _coords(n):
    x = (np.arange(n) - (n - 1) / 2) / n          # [D], hcipy pixel centres
    return np.meshgrid(x, x)                       # X[y, x], Y[y, x]


def _unit_rms(pupil, phase):
    """Phase mode with piston removed and 1 rad RMS over the pupil (intensity weighted)."""
    w = pupil.transmission ** 2
    ph = np.ravel(phase)
    ph = ph - np.sum(w * ph) / w.sum()
    return ph / math.sqrt(np.sum(w * ph ** 2) / w.sum())


def _modes(pupil):
    X, Y = _coords(pupil.n_px)
    return {
        "tilt": _unit_rms(pupil, X),
        "defocus": _unit_rms(pupil, X ** 2 + Y ** 2),
        "sine5": _unit_rms(pupil, np.sin(2 * np.pi * 5 * X + 0.3)),   # 5 cycles/D: high order at 16 subap
    }


def _opd(phase_rad, lam):
    return phase_rad * lam / (2 * np.pi)


# fixture pupil32 (the VLT pupil on 32 px): tests/conftest.py


@pytest.fixture(scope="module")
def sensors(pupil32):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {
            "pyr3": (PyramidWFS(pupil32, LAM_R, n_subap=16, sides=3), LAM_R),
            "pyr4_mod3": (PyramidWFS(pupil32, LAM_R, n_subap=16, sides=4, modulation_lod=3.0,
                                     modulation_steps=20), LAM_R),
            "zer_pi8": (ZernikeWFS(pupil32, LAM_B, n_subap=16, phase_shift_rad=math.pi / 8), LAM_B),
        }


# --------------------------------------------------------------------------- optics
@pytest.mark.parametrize("name", ["pyr3", "pyr4_mod3", "zer_pi8"])
def test_flat_wavefront_gives_zero_signal(sensors, name):
    wfs, _ = sensors[name]
    s = wfs.signal(wfs.image(np.zeros(wfs.n_px ** 2)))
    assert s.dtype == np.float32 and s.shape == (wfs.n_signals,)
    assert np.abs(s).max() < 1e-6
    # the normalised reference has mean 1 (signal convention)
    assert abs(wfs.reference_signal.mean() - 1) < 1e-5


@pytest.mark.parametrize("name", ["pyr3", "pyr4_mod3", "zer_pi8"])
def test_small_phase_response_is_linear_and_push_pull_symmetric(sensors, name):
    # s(a) = a L + a^2 Q + a^3 C: the push-pull slope (s(a) - s(-a)) / 2a = L + a^2 C deviates
    # from L by O(a^2) and the even part |s(a) + s(-a)| / |s(a) - s(-a)| = a |Q|/|L| grows
    # as a. With |C|/|L| <~ 2 and |Q|/|L| <~ 1 for these modes: tolerances 2 % on the
    # slope at 0.05 rad (8 a^2) and 0.1 on the even part (2 a), plus the scaling itself.
    wfs, lam = sensors[name]
    for mode_name, mode in _modes(wfs.pupil).items():
        res = {}
        for a in (0.005, 0.02, 0.05):
            sp = wfs.measure(_opd(a * mode, lam))
            sm = wfs.measure(_opd(-a * mode, lam))
            res[a] = ((sp - sm) / (2 * a), np.linalg.norm(sp + sm) / np.linalg.norm(sp - sm))
        lin = res[0.005][0]
        assert np.linalg.norm(lin) > 1.0, mode_name            # a real response (signals ~ 1 per pixel)
        dev = {a: np.linalg.norm(res[a][0] - lin) / np.linalg.norm(lin) for a in (0.02, 0.05)}
        assert dev[0.05] < 0.02, (mode_name, dev)
        assert 4.0 < dev[0.05] / dev[0.02] < 8.5, (mode_name, dev)       # a^2: 6.25
        assert res[0.05][1] < 0.1, (mode_name, res[0.05][1])
        assert 2.2 < res[0.05][1] / res[0.02][1] < 2.8, mode_name        # a: 2.5


def test_pyramid_reproduces_hcipy():
    # Independent implementation: hcipy's PyramidWavefrontSensorOptics (4 faces, pupils
    # 1.5 D apart, q = 3, circular field stop of n/2 lambda/D, MFTs). Same physics, same
    # focal sampling: the images must agree to float32 precision. hcipy propagates with two
    # forward Fourier transforms (a lens relay), which inverts the re-imaged plane; ours
    # uses FFT then inverse FFT (upright pupil images), so hcipy's frame is compared flipped.
    import hcipy

    n, D = 32, 8.0
    pup = make_circular_pupil(n)
    mine = PyramidWFS(pup, LAM_R, n_subap=n, sides=4, padding=3, field_stop_lod=n / 2)
    og = hcipy.make_pupil_grid(3 * n, 3 * D)
    ref = hcipy.PyramidWavefrontSensorOptics(pup.grid, og, separation=1.5 * D, pupil_diameter=D,
                                             wavelength_0=LAM_R, q=3, num_airy=n / 2)
    X, Y = _coords(n)
    phase = 2 * np.pi * (0.3 * X - 0.2 * Y) + 0.4 * np.cos(2 * np.pi * 3 * Y + 0.5)   # tilt + a sine
    for ph in (np.zeros(n * n), phase.ravel()):
        wf = hcipy.Wavefront(hcipy.Field(pup.transmission * np.exp(1j * ph), pup.grid), LAM_R)
        wf.total_power = 1
        h = np.asarray(ref.forward(wf).power.shaped)[::-1, ::-1]
        img = mine.image(_opd(ph, LAM_R))
        assert np.abs(img - h).max() < 1e-5 * h.max()


@pytest.mark.parametrize("sides", [3, 4])
def test_pyramid_pupil_images_are_separate_and_conserve_flux(sides):
    pup = make_circular_pupil(32)
    wfs = PyramidWFS(pup, LAM_R, n_subap=16, sides=sides)
    n = wfs.n_px
    # geometry: pupil centres at least 1.4 pupil diameters apart in the periodic field
    # (optimum 1.5 D at padding 3 minus the rounding to detector pixels), windows inside
    d = wfs.shifts_px[:, None, :] - wfs.shifts_px[None, :, :]
    d = (d + wfs.n_fft / 2) % wfs.n_fft - wfs.n_fft / 2
    dist = np.hypot(d[..., 0], d[..., 1])[~np.eye(sides, dtype=bool)]
    assert dist.min() >= 1.4 * n
    assert np.all(wfs.pupil_origins >= 0)
    assert np.all(wfs.pupil_origins + wfs.n_subap <= wfs.detector_shape[0])
    assert wfs.pupil_windows().sum() == sides * wfs.n_subap ** 2          # disjoint windows
    assert wfs.n_signals == sides * int(wfs.valid_subapertures.sum())
    # flux: the periodic FFT field loses nothing (Parseval)
    ref = wfs.reference
    assert abs(ref.sum() - 1) < 1e-5
    s = wfs.n_subap
    per = np.array([ref[oy:oy + s, ox:ox + s].sum() for oy, ox in wfs.pupil_origins])
    # Unmodulated, the pyramid edges diffract much light outside the geometric pupils (the
    # Hilbert-transform tails of the knife edges): 60-80 % of the light is in the windows. Per pupil: equal by symmetry for 4 faces; for 3 faces
    # the square focal sampling breaks the 3-fold symmetry by ~4 % (module docstring).
    assert 0.6 < per.sum() < 0.8
    assert (per.max() - per.min()) / per.mean() < (0.06 if sides == 3 else 0.01)
    # modulating brings the light back into the pupils (geometric-optics limit): the window
    # fraction grows with the radius and exceeds 0.95 at 6 lambda/D
    fr = [per.sum()]
    for r in (1.0, 3.0, 6.0):
        w = PyramidWFS(pup, LAM_R, n_subap=16, sides=sides, modulation_lod=r,
                       modulation_steps=PyramidWFS.min_modulation_steps(r))
        fr.append(w.reference[w.pupil_windows()].sum())
    assert np.all(np.diff(fr) > 0) and fr[-1] > 0.95, fr


def test_pyramid_geometry_rules():
    # 3 pupils at 120 deg need padding >= 3 (2.37 strictly); 4 pupils fit at padding 2
    with pytest.raises(ValueError):
        pyramid_geometry(32, 16, 3, 2)
    sh, _ = pyramid_geometry(32, 16, 4, 2)
    assert np.all(np.abs(sh) == 16)                   # N/4 per axis
    sh, _ = pyramid_geometry(120, 60, 3, 3)           # paper sampling: r = N / (2 sqrt 3) = 103.9
    assert sh.tolist() == [[104, 0], [-52, -90], [-52, 90]]
    with pytest.raises(ValueError):
        PyramidWFS(make_pupil(32), n_subap=12)         # 12 does not divide 32


def test_unmodulated_pyramid_is_more_sensitive_at_low_order(pupil32):
    # The modulated pyramid's tilt gain falls as ~1 / (pi r_mod / 2) once r_mod >> 1 lambda/D
    # (geometric regime), while the unmodulated one keeps the diffraction-limited gain:
    # expect a factor of several at 3 lambda/D.
    tilt = _modes(pupil32)["tilt"]
    a = 0.01
    gains = {}
    for r in (0.0, 3.0):
        w = PyramidWFS(pupil32, LAM_R, n_subap=16, sides=4, modulation_lod=r, modulation_steps=20)
        gains[r] = np.linalg.norm(w.measure(_opd(a * tilt, LAM_R)) - w.measure(_opd(-a * tilt, LAM_R))) / (2 * a)
    assert gains[0.0] > 3 * gains[3.0], gains


def test_modulation_sampling_warning(pupil32):
    with pytest.warns(UserWarning, match="modulation_steps"):
        PyramidWFS(pupil32, n_subap=16, sides=4, modulation_lod=3.0, modulation_steps=12)
    assert PyramidWFS.min_modulation_steps(3.0) == 19


def test_polychromatic_pyramid_is_achromatic_in_lambda_over_d(pupil32):
    # The mask is the same in lambda/D at every wavelength (achromatic deviation), so a flat
    # wavefront gives the same image at every lambda and, to first order, a fixed OPD gives
    # the monochromatic response scaled by lambda0 / lambda (phase = 2 pi OPD / lambda).
    lams = [1500e-9, 1600e-9, 1700e-9]
    poly = PyramidWFS(pupil32, LAM_R, n_subap=16, polychromatic_wavelengths_m=lams)
    mono = PyramidWFS(pupil32, LAM_R, n_subap=16)
    assert np.abs(poly.reference - mono.reference).max() < 1e-7
    mode = _modes(pupil32)["defocus"]
    a = 0.003
    resp = lambda w: (w.measure(_opd(a * mode, LAM_R)) - w.measure(_opd(-a * mode, LAM_R))) / (2 * a)
    expect = np.mean([LAM_R / lam for lam in lams]) * resp(mono)
    assert np.linalg.norm(resp(poly) - expect) < 1e-3 * np.linalg.norm(expect)
    # weights: all the light at one wavelength = the monochromatic sensor there
    only = PyramidWFS(pupil32, LAM_R, n_subap=16, polychromatic_wavelengths_m=lams, polychromatic_weights=[0, 0, 1])
    at1700 = PyramidWFS(pupil32, 1700e-9, n_subap=16)
    opd = _opd(0.5 * mode, LAM_R)
    assert np.abs(only.image(opd) - at1700.image(opd)).max() < 1e-7


@pytest.mark.parametrize("k", [6, 8])
def test_zernike_small_phase_response_matches_theory(k):
    # dI/dphi = 2 P b0 sin(theta) for a phase whose spectrum misses the dot (zernike.py
    # docstring), b0 from the analytic Hankel transform of the Airy amplitude (independent
    # of the MFT). k cycles/D puts the phase at k lambda/D from the dot; what still leaks
    # into it (Airy wings) is the residual.
    n = 48
    pup = make_circular_pupil(n)
    X, Y = _coords(n)
    R = np.hypot(X, Y)
    mode = np.sin(2 * np.pi * k * X + 0.4) * np.cos(2 * np.pi * 2 * Y)
    b0 = clear_pupil_b0(R, 1.06)
    sel = (pup.transmission.reshape(n, n) == 1) & (R < 0.45)
    flux = np.sum(pup.transmission ** 2)
    a = 0.01
    resp = {}
    for theta in (math.pi / 2, math.pi / 8):
        w = ZernikeWFS(pup, LAM_B, n_subap=n, phase_shift_rad=theta)
        # reference intensity: P^2 + 2 b0^2 (1 - cos) - 2 P b0 (1 - cos)
        i0 = 1 + 2 * b0 ** 2 * (1 - math.cos(theta)) - 2 * b0 * (1 - math.cos(theta))
        assert np.abs(w.reference * flux - i0)[sel].max() < 1e-3
        d = (w.image(_opd(a * mode, LAM_B).ravel()) - w.image(_opd(-a * mode, LAM_B).ravel())) / (2 * a) * flux
        pred = 2 * b0 * math.sin(theta) * mode
        err = np.sqrt(np.mean((d - pred)[sel] ** 2) / np.mean(pred[sel] ** 2))
        assert err < 0.015, (theta, err)
        resp[theta] = d[sel]
    ratio = np.dot(resp[math.pi / 8], resp[math.pi / 2]) / np.dot(resp[math.pi / 2], resp[math.pi / 2])
    assert abs(ratio - math.sin(math.pi / 8)) < 1e-3       # sin(pi/8) / sin(pi/2) = 0.3827


def test_zernike_b0_centre_value():
    # b0(0) = 1 - J0(pi d / 2) = 0.5819 for d = 1.06 lambda/D (clear circular pupil)
    from scipy.special import j0

    assert abs(clear_pupil_b0(0.0, 1.06) - (1 - j0(math.pi * 1.06 / 2))) < 1e-10
    n = 48
    w = ZernikeWFS(make_circular_pupil(n), LAM_B, n_subap=n)
    b = w.dot_filtered(np.zeros(n * n))
    X, Y = _coords(n)
    inside = w.pupil.transmission.reshape(n, n) == 1
    assert np.abs(b - clear_pupil_b0(np.hypot(X, Y), 1.06))[inside].max() < 2e-3


def test_opd_size_is_checked(sensors):
    wfs, _ = sensors["zer_pi8"]
    with pytest.raises(ValueError):
        wfs.image(np.zeros(10))


# --------------------------------------------------------------------------- detector
def _predicted_signal_variance(wfs, img, var_pix):
    """Delta-method variance of s_i = n x_i / sum(x) for independent pixel variances."""
    I = np.ravel(img)[wfs.valid_index].astype(float)
    u = np.ravel(var_pix)[wfs.valid_index] if np.ndim(var_pix) else np.full(I.size, var_pix)
    S, n = I.sum(), I.size
    return (n / S) ** 2 * (u - 2 * (I / S) * u + (I / S) ** 2 * u.sum())


def _measured(wfs, det, img, k):
    s = np.array([wfs.signal(det.read(img)) for _ in range(k)], dtype=float)
    return s.var(axis=0, ddof=1), s.mean(axis=0)


def test_detector_photon_budget():
    # SPEC 3: R-WFS 4.1e5 ph/ms at 4 kHz, duty cycle 0.8 -> 82 000 photons per frame
    det = Detector(4.1e5, 1 / 4000, duty_cycle=0.8, rng=np.random.default_rng(0))
    assert det.n_photons == pytest.approx(82000.0)


def test_measurement_variance_scales_as_one_over_photons(sensors):
    # SPEC 9: WFS measurement variance ~ 1/N_photons. Read noise 0, F = 1: Poisson only,
    # var(s_i) = (n/S)^2 (I_i/N)(1 - I_i/S) to first order. K frames give each pixel's
    # variance to sqrt(2/(K-1)) and the sum over ~1000 independent pixels to
    # sqrt(2 sum v^2 / (K-1)) / sum v ~ 0.2 %: tolerances of 5 sigma (3 % on the sum, 2.5 %
    # here as sigma is computed), and the 1e4/1e6 ratio = 100 within sqrt(2) x that.
    wfs, _ = sensors["pyr3"]
    img = wfs.image(_opd(0.2 * _modes(wfs.pupil)["defocus"], LAM_R))
    K = 300
    tot = {}
    for n_ph in (1e4, 1e6):
        det = Detector(n_ph, 1e-3, duty_cycle=1.0, excess_noise_factor=1.0, read_noise_e=0.0,
                       rng=np.random.default_rng(7))
        assert det.n_photons == pytest.approx(n_ph)
        var, mean = _measured(wfs, det, img, K)
        pred = _predicted_signal_variance(wfs, img, np.ravel(img) / n_ph)
        sigma = math.sqrt(2 * np.sum(pred ** 2) / (K - 1)) / pred.sum()
        assert abs(var.sum() / pred.sum() - 1) < 5 * sigma + 2e-3, (n_ph, var.sum() / pred.sum(), sigma)
        # unbiased: the mean noisy signal is the noiseless one (within 5 sigma of the mean)
        s0 = wfs.signal(img)
        assert np.sum((mean - s0) ** 2 / (pred / K)) / s0.size < 1.2
        tot[n_ph] = (var.sum(), sigma)
    ratio = tot[1e4][0] / tot[1e6][0]
    assert abs(ratio / 100 - 1) < 5 * math.sqrt(2) * tot[1e4][1] + 2e-3, ratio


@pytest.mark.parametrize("model", ["gamma", "scaled_poisson"])
def test_excess_noise_factor_multiplies_variance(sensors, model):
    # variance x F (SPEC 3): F = 1.3 vs F = 1 at the same flux, ratio 1.3 within 5 sigma
    wfs, _ = sensors["zer_pi8"]
    img = wfs.reference
    K = 400
    v = {}
    for F in (1.0, 1.3):
        det = Detector(3e4, 1e-3, duty_cycle=1.0, excess_noise_factor=F, read_noise_e=0.0,
                       rng=np.random.default_rng(11), excess_model=model)
        v[F] = _measured(wfs, det, img, K)[0].sum()
    pred = _predicted_signal_variance(wfs, img, np.ravel(img) / 3e4)
    sigma = math.sqrt(2 * np.sum(pred ** 2) / (K - 1)) / pred.sum()
    assert abs(v[1.3] / v[1.0] / 1.3 - 1) < 5 * math.sqrt(2) * sigma, (v, sigma)


def test_read_noise_adds_its_variance(sensors):
    # 3 e- RMS of read noise at 2e3 photons (~10 per valid pixel): pixel variance
    # I/N + (3/N)^2, predicted by the same delta-method formula
    wfs, _ = sensors["zer_pi8"]
    img = wfs.reference
    n_ph, rn, K = 2e3, 3.0, 400
    det = Detector(n_ph, 1e-3, duty_cycle=1.0, excess_noise_factor=1.0, read_noise_e=rn,
                   rng=np.random.default_rng(3))
    var, _ = _measured(wfs, det, img, K)
    pred = _predicted_signal_variance(wfs, img, np.ravel(img) / n_ph + (rn / n_ph) ** 2)
    poisson_only = _predicted_signal_variance(wfs, img, np.ravel(img) / n_ph)
    assert pred.sum() > 1.5 * poisson_only.sum()            # read noise matters here
    sigma = math.sqrt(2 * np.sum(pred ** 2) / (K - 1)) / pred.sum()
    assert abs(var.sum() / pred.sum() - 1) < 5 * sigma + 2e-3


def test_detector_disabled_and_reproducible(sensors):
    wfs, _ = sensors["pyr3"]
    img = wfs.reference
    off = Detector(4.1e5, 1 / 4000, enabled=False)
    assert off.read(img) is img
    a = Detector(4.1e5, 1 / 4000, rng=np.random.default_rng(42))
    b = Detector(4.1e5, 1 / 4000, rng=np.random.default_rng(42))
    c = Detector(4.1e5, 1 / 4000, rng=np.random.default_rng(43))
    fa = [a.read(img) for _ in range(3)]
    fb = [b.read(img) for _ in range(3)]
    assert all(np.array_equal(x, y) for x, y in zip(fa, fb))
    assert not np.array_equal(fa[0], fa[1])
    assert not np.array_equal(fa[0], c.read(img))
    assert fa[0].dtype == np.float32 and fa[0].shape == img.shape
    assert abs(fa[0].sum() - 1) < 0.02                    # normalised back to ~1
    with pytest.raises(ValueError):
        Detector(4.1e5, 1 / 4000)                          # enabled needs a Generator


def test_detector_pixel_subset_gives_the_same_statistics(sensors):
    # reading only the valid pixels: the others are 0 and the signal keeps its statistics
    wfs, _ = sensors["pyr3"]
    img = wfs.reference
    det = Detector(1e4, 1e-3, duty_cycle=1.0, rng=np.random.default_rng(5), pixels=wfs.valid_index)
    frame = det.read(img)
    assert np.all(frame.ravel()[~wfs.valid.ravel()] == 0)
    K = 300
    var, _ = _measured(wfs, det, img, K)
    pred = _predicted_signal_variance(wfs, img, 1.3 * np.ravel(img) / 1e4 + (0.3 / 1e4) ** 2)
    sigma = math.sqrt(2 * np.sum(pred ** 2) / (K - 1)) / pred.sum()
    assert abs(var.sum() / pred.sum() - 1) < 5 * sigma + 2e-3


def test_factory_from_config(pupil32):
    from ristretto_grid.config import BWFSConfig, RWFSConfig
    from ristretto_grid.wfs.factory import band_wavelengths, make_wfs

    r = make_wfs(RWFSConfig(), pupil32, 16, 3)
    assert isinstance(r, PyramidWFS) and r.sides == 3 and r.modulation_lod == 0 and r.wavelength_m == 1600e-9
    b = make_wfs(BWFSConfig(), pupil32, 16, 3)
    assert isinstance(b, ZernikeWFS) and b.phase_shift_rad == pytest.approx(math.pi / 8)
    poly = make_wfs(RWFSConfig(polychromatic=True, n_wavelengths=2, band_m=[1500e-9, 1700e-9]), pupil32, 16, 3)
    assert np.allclose(poly.wavelengths_m, [1550e-9, 1650e-9])
    assert np.allclose(band_wavelengths([1500e-9, 1700e-9], 3), [1533.33e-9, 1600e-9, 1666.67e-9], rtol=1e-5)
    with pytest.raises(ValueError):
        make_wfs(RWFSConfig(type="shack"), pupil32, 16, 3)


@pytest.mark.parametrize("lam", [0.05, 1.0, 4.2, 12.0, 24.9, 40.0])
def test_detector_poisson_sampler_has_poisson_moments(lam):
    # inversion below a mean of 25, numpy's sampler above: mean and variance lam. With
    # n = 2e5 draws the sample mean has sigma sqrt(lam / n) and the variance sigma
    # lam sqrt((2 + 1/lam) / n); tolerances 5 sigma.
    n = 200_000
    det = Detector(1.0, 1e-3, duty_cycle=1.0, excess_noise_factor=1.0, read_noise_e=0.0,
                   rng=np.random.default_rng(11))
    k = det._poisson(np.full(n, lam))
    assert np.all(k == np.round(k)) and k.min() >= 0
    assert abs(k.mean() - lam) < 5 * math.sqrt(lam / n)
    assert abs(k.var() - lam) < 5 * lam * math.sqrt((2 + 1 / lam) / n)


def test_detector_poisson_sampler_matches_the_pmf():
    # chi-square of the histogram of 1e5 draws at lam = 4 against the Poisson pmf
    # (bins k = 0..11 and the tail >= 12): 12 degrees of freedom, P(chi2 > 40) ~ 7e-5
    from scipy.stats import poisson
    n, lam = 100_000, 4.0
    det = Detector(1.0, 1e-3, duty_cycle=1.0, excess_noise_factor=1.0, read_noise_e=0.0,
                   rng=np.random.default_rng(12))
    k = det._poisson(np.full(n, lam)).astype(int)
    obs = np.append(np.bincount(np.minimum(k, 12), minlength=13)[:12], np.sum(k >= 12))
    exp = n * np.append(poisson.pmf(np.arange(12), lam), poisson.sf(11, lam))
    assert np.sum((obs - exp) ** 2 / exp) < 40


@pytest.mark.parametrize("sides", [3, 4])
def test_pyramid_windowed_image_gives_the_full_frame_signal(pupil32, sides):
    # the loop's windowed frame: same valid pixels as the full frame (float32 rounding),
    # zero outside the pupil-image windows
    wfs = PyramidWFS(pupil32, LAM_R, n_subap=16, sides=sides)
    opd = _opd(0.5 * _modes(wfs.pupil)["defocus"], LAM_R).ravel()
    full, win = wfs.image(opd), wfs.image(opd, windows_only=True)
    v = wfs.valid_index
    assert np.abs(full.ravel()[v] - win.ravel()[v]).max() < 1e-6 * full.max()
    assert np.all(win[~wfs.pupil_windows()] == 0)
    assert np.abs(full[wfs.pupil_windows()] - win[wfs.pupil_windows()]).max() < 1e-6 * full.max()
    assert np.abs(wfs.signal(full) - wfs.signal(win)).max() < 1e-5


@pytest.mark.parametrize("kw", [dict(modulation_lod=0.0), dict(modulation_lod=3.0, modulation_steps=19),
                                dict(modulation_lod=2.0, modulation_steps=13,
                                     polychromatic_wavelengths_m=[1500e-9, 1600e-9, 1700e-9])])
def test_pyramid_linear_response_is_the_push_pull_limit(pupil32, kw):
    # push-pull at +-0.01 rad differs from the exact derivative by O(0.01^2) x |cubic / linear|:
    # bound 2e-3 per mode (float32 rounding included)
    from ristretto_grid.control.calibration import interaction_matrix, push_pull_amplitude_m
    wfs = PyramidWFS(pupil32, LAM_R, n_subap=16, **kw)
    m = _modes(wfs.pupil)
    x = np.asarray(wfs.pupil.grid.x) / 8.0
    modes = np.array([m["defocus"], np.cos(2 * np.pi * 3 * x), np.random.default_rng(0).standard_normal(x.size)])
    modes /= np.sqrt(np.mean(modes ** 2, axis=1, keepdims=True))
    D = interaction_matrix(wfs, modes, push_pull_amplitude_m(LAM_R))
    J = wfs.linear_response(modes)
    assert J.shape == D.shape and J.dtype == np.float32
    rel = np.linalg.norm(D - J, axis=0) / np.linalg.norm(D, axis=0)
    assert np.all(rel < 2e-3), rel


@pytest.mark.parametrize("F, rn, flux", [(1.3, 0.3, 4.1e5), (1.0, 0.0, 4.1e5), (1.0, 0.5, 3e7), (1.3, 0.0, 1e3)])
def test_detector_fused_read_is_bit_identical_to_numpy_path(F, rn, flux):
    """The compiled read of a windowed float32 frame (Detector._read_fused) draws the same
    random numbers in the same order and rounds as the numpy path does: the same frame to the
    bit and the same generator state after it (means below and above the inversion limit 25;
    flux 3e7 ph/ms puts most pixels above)."""
    from ristretto_grid.wfs.detector import Detector

    rng = np.random.default_rng(5)
    img = (rng.random((90, 90)) ** 3 / 3000).astype(np.float32)
    img[0, 0] = 0.0
    pix = np.sort(rng.choice(img.size, 4000, replace=False)).astype(np.intp)
    pix[0] = 0
    a = Detector(flux, 1 / 4000, excess_noise_factor=F, read_noise_e=rn,
                 rng=np.random.default_rng(9), pixels=pix)
    b = Detector(flux, 1 / 4000, excess_noise_factor=F, read_noise_e=rn,
                 rng=np.random.default_rng(9), pixels=pix)
    for _ in range(3):
        fa = a.read(img)                                   # fused
        fb = b.read(img.astype(np.float64)).astype(np.float32)   # numpy path (float64 input)
        np.testing.assert_array_equal(fa, fb)
    assert a.rng.random() == b.rng.random()
