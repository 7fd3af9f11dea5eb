"""Disturbances besides turbulence (SPEC section 5): low-wind effect and vibrations, unit level.

Models and units: ristretto_grid/optics/lwe.py and optics/vibration.py docstrings. No frame loop here.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.signal

from ristretto_grid.config import (ConfigError, VibrationConfig, VibrationPeakConfig, as_structured, compose,
                                   physics_dict, run_id, to_plain)
from ristretto_grid.grid.expand import expand
from ristretto_grid.optics import lwe as L
from ristretto_grid.optics import vibration as V
from ristretto_grid.optics.disturbances import Disturbance, ModalSeries, build_disturbances
from ristretto_grid.optics.dm import HODM
from ristretto_grid.optics.pupil import make_pupil
from ristretto_grid.servo import Integrator

PETAL_100NM_Q0 = "lwe.modes=[{kind:petal,amplitude_m:1e-7,static:true,quadrants:[0],terms:[piston]}]"


@pytest.fixture(scope="module")
def pupil96():
    return make_pupil(96)


@pytest.fixture(scope="module")
def pupil64():
    return make_pupil(64)


def _cfg(*ov):
    return compose(["lwe.enabled=true", *ov])


def _build(cfg, pupil, hodm, duration_s, rng):
    """build_disturbances of a composed run config."""
    c = as_structured(cfg)
    return build_disturbances(c.lwe, c.vibration, c.xao.rate_hz, pupil, hodm, duration_s, rng)


# --------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("n_px", [32, 96, 120])
def test_spiders_separate_the_expected_quadrants(n_px):
    p = make_pupil(n_px)
    assert L.spider_quadrants(p) == [(0, 3), (2, 3), (1, 2), (0, 1)]


def test_spider_geometry_matches_the_pupil(pupil96):
    """The (grey) pixels the spiders obscure lie on the spider centre lines (within width/2 + half a
    pixel diagonal), and no other pixel of the annulus is obscured."""
    p = pupil96
    x, y = np.asarray(p.grid.x), np.asarray(p.grid.y)
    r = np.hypot(x, y)
    annulus = (r > 0.8) & (r < 3.9)
    dark = annulus & (p.transmission < 0.999)
    d = np.min([s.distance_m(x, y) for s in L.vlt_spiders()], axis=0)
    reach = 0.02 + p.pixel_m / math.sqrt(2)
    assert dark.sum() > 100
    assert np.all(d[dark] < reach)
    assert np.all(p.transmission[annulus & (d > reach)] == 1.0)
    assert np.all(p.transmission[annulus & (d < 0.02 - p.pixel_m / math.sqrt(2))] < 1.0)


# --------------------------------------------------------------------------- petal
def test_petal_piston_is_exactly_the_step_on_its_quadrant(pupil96):
    """100 nm piston on quadrant 0: OPD = 100 nm x f_0 (1 inside, 0 on the other quadrants, one-pixel edge)."""
    p = pupil96
    cfg = _cfg(PETAL_100NM_Q0)
    (d,) = _build(cfg, p, None, 0.01, np.random.default_rng(0))
    assert isinstance(d, Disturbance)
    opd = d.opd_m(0.0)
    assert opd.dtype == np.float32 and opd.shape == (96 * 96,)
    np.testing.assert_array_equal(opd, d.opd_m(0.0037))          # static
    f0 = L.quadrant_fractions(p)[0]
    inside, others = f0 == 1.0, (f0 == 0.0) & (p.transmission > 0)
    assert inside.sum() > 1500 and others.sum() > 4000
    assert np.all(opd[inside] == np.float32(1e-7))
    assert np.all(opd[others] == 0.0)
    np.testing.assert_allclose(opd, 1e-7 * f0, rtol=1e-6, atol=1e-15)   # sharp at the pupil sampling
    # across spider 0 (quadrants 0 | 3) and spider 3 (0 | 1): the two sides differ by exactly 100 nm
    x, y = np.asarray(p.grid.x), np.asarray(p.grid.y)
    geo = L.vlt_spiders()
    for j, other in ((0, 3), (3, 1)):
        near = geo[j].distance_m(x, y) < 0.02 + 2 * p.pixel_m
        fo = L.quadrant_fractions(p)[other]
        a, b = opd[near & inside], opd[near & (fo == 1.0)]
        assert a.size > 10 and b.size > 10
        assert np.all(a - b.mean() == np.float32(1e-7)) and np.all(b == 0)


def test_petal_tip_tilt_are_unit_rms_ramps_on_their_quadrant(pupil96):
    p = pupil96
    B = L.petal_basis(p, [2], ["piston", "tip", "tilt"])
    seg = p.segments[2] / p.segments[2].sum()
    x, y = np.asarray(p.grid.x), np.asarray(p.grid.y)
    inside = L.quadrant_fractions(p)[2] == 1.0
    for m, u in ((B[1], x), (B[2], y)):
        # a ramp along u with zero mean and unit RMS over the quadrant (weights: its segment)
        slope = np.polyfit(u[inside], m[inside], 1)[0]
        assert slope > 0
        ramp = np.where(p.segments[2] > 0, m / np.where(L.quadrant_fractions(p)[2] > 0,
                                                        L.quadrant_fractions(p)[2], 1), 0)
        assert abs(seg @ ramp) < 1e-12 and seg @ ramp ** 2 == pytest.approx(1.0, rel=1e-12)
        np.testing.assert_allclose(m[inside], slope * (u[inside] - u[inside].mean()) + m[inside].mean(), atol=1e-9)
        assert np.all(m[L.quadrant_fractions(p)[2] == 0] == 0)


# --------------------------------------------------------------------------- local cooling
def test_local_cooling_step_at_the_spider_and_exponential_decay(pupil96):
    """200 nm across spider 0, w = 0.3 m: +-100 nm at the spider's edges, e-fold length w, 0 elsewhere."""
    p = pupil96
    s, w = 200e-9, 0.3
    cfg = _cfg(f"lwe.modes=[{{kind:cooling,amplitude_m:{s},static:true,spiders:[0]}}]",
               f"lwe.cooling_width_m={w}")
    (d,) = _build(cfg, p, None, 0.01, np.random.default_rng(0))
    opd = d.opd_m(0.0).astype(np.float64)
    frac = L.quadrant_fractions(p)
    x, y = np.asarray(p.grid.x), np.asarray(p.grid.y)
    sp = L.vlt_spiders()[0]
    dist = sp.distance_m(x, y) - 0.5 * sp.width_m                   # from the spider's edge [m]
    mid = (x < -1.5) & (x > -3.5) & (dist < 3 * w) & (dist > 0)
    for q, sign in ((0, 1.0), (3, -1.0)):
        sel = mid & (frac[q] == 1.0)
        assert sel.sum() > 50
        slope, icpt = np.polyfit(dist[sel], np.log(sign * opd[sel]), 1)
        assert math.exp(icpt) == pytest.approx(s / 2, rel=1e-4)     # the edge value: half the step
        assert -1.0 / slope == pytest.approx(w, rel=1e-4)            # e-fold width
        at_w = sel & (np.abs(dist - w) < 0.6 * p.pixel_m)
        np.testing.assert_allclose(sign * opd[at_w], s / 2 * np.exp(-dist[at_w] / w), rtol=1e-5)
        assert np.all(np.abs(sign * opd[at_w] / (s / 2) - math.exp(-1)) < p.pixel_m / w)
    assert np.all(opd[(frac[1] + frac[2]) == 1.0] == 0.0)
    # the discontinuity: pixels just either side of the spider differ by ~ s (minus the decay over ~1 px)
    side_a = mid & (frac[0] == 1.0) & (dist < 1.5 * p.pixel_m)
    side_b = mid & (frac[3] == 1.0) & (dist < 1.5 * p.pixel_m)
    step = opd[side_a].mean() - opd[side_b].mean()
    assert s * math.exp(-1.5 * p.pixel_m / w) < step < s


def test_infinite_cooling_width_is_the_petal_piston(pupil96):
    p = pupil96
    C = L.cooling_basis(p, [0, 1, 2, 3], math.inf)
    P = L.petal_basis(p, [0, 1, 2, 3], ["piston"])
    for j, (qa, qb) in enumerate(L.spider_quadrants(p)):
        np.testing.assert_allclose(C[j], 0.5 * (P[qa] - P[qb]), atol=1e-15)
    cfg = compose(["lwe.enabled=true", "lwe.cooling_width_m=inf",
                   "lwe.modes=[{kind:cooling,amplitude_m:1e-7,static:true,spiders:[1]}]"])
    (d,) = _build(cfg, p, None, 0.01, np.random.default_rng(0))
    np.testing.assert_allclose(d.opd_m(0.0), 0.5e-7 * (P[2] - P[3]), rtol=1e-6, atol=1e-15)


# --------------------------------------------------------------------------- smooth
def test_smooth_pattern_is_in_the_hodm_range(pupil64):
    """Smooth = HODM fit of the petal pattern: refitting it leaves < 1 % (measured 0.12 %) where the
    petal pattern itself leaves > 10 % (measured 16.7 %, 64 px, 21 x 21 actuators); 1 um fits the stroke."""
    p = pupil64
    h = HODM(p, n_across=21)
    wn = p.transmission / p.transmission.sum()
    cfg = _cfg("lwe.modes=[{kind:smooth,amplitude_m:1e-6,static:true,weights:[1,-1,1,-1]}]")
    (d,) = _build(cfg, p, h, 0.01, np.random.default_rng(0))
    sm = d.opd_m(0.0).astype(np.float64)
    petal = 1e-6 * np.array([1.0, -1, 1, -1]) @ L.petal_basis(p)

    def rms(a):
        return math.sqrt(wn @ (a - wn @ a) ** 2)

    refit = h.opd_m(h.fit_commands(sm)).astype(np.float64)
    assert rms(sm - refit) < 0.01 * rms(sm)
    assert rms(petal - h.opd_m(h.fit_commands(petal))) > 0.1 * rms(petal)
    assert rms(petal - sm) > 0.1 * rms(petal)
    assert rms(sm) == pytest.approx(rms(petal), rel=0.05)
    assert np.max(np.abs(h.fit_commands(sm))) < 0.5 * h.stroke_m          # representable, no clipping


# --------------------------------------------------------------------------- random processes
def test_gauss_markov_rms_correlation_and_stationary_start():
    """sigma = 100 nm, f_c = 2 Hz (T = 79.6 ms), dt = 1 ms, 32 x 50 s. Statistical 1-sigma: ~0.7 % on
    the RMS and ~0.015 on the autocorrelation; tolerances 3 % and 0.04."""
    sig, fc, dt = 100e-9, 2.0, 1e-3
    a = L.gauss_markov(50_000, 32, dt, sig, fc, np.random.default_rng(3))
    assert a.std() == pytest.approx(sig, rel=0.03)
    T = 1.0 / (2 * math.pi * fc)
    z = a / a.std()
    for lag in (20, 80, 160):
        r = float(np.mean(z[lag:] * z[:-lag]))
        assert r == pytest.approx(math.exp(-lag * dt / T), abs=0.04)
    # full amplitude from t = 0: the first sample already has the stationary spread (4000 series, 1.1 %)
    a0 = L.gauss_markov(2, 4000, dt, sig, fc, np.random.default_rng(4))
    assert a0[0].std() == pytest.approx(sig, rel=0.05) and a0[1].std() == pytest.approx(sig, rel=0.05)
    # the analytic PSD integrates to sigma^2
    assert scipy.integrate.quad(lambda f: L.gauss_markov_psd(f, sig, fc), 0, np.inf)[0] == pytest.approx(sig ** 2, rel=1e-6)
    # seeded
    np.testing.assert_array_equal(a, L.gauss_markov(50_000, 32, dt, sig, fc, np.random.default_rng(3)))


def _welch_slope(a, dt, lo_hz, hi_hz):
    """Log-log slope of the mean Welch PSD of the series ``a`` (n, k) between lo_hz and hi_hz, and
    the PSD itself on those bins."""
    f, p = scipy.signal.welch(a, fs=1.0 / dt, nperseg=8192, axis=0)
    p = p.mean(axis=1)
    m = (f >= lo_hz) & (f <= hi_hz)
    return float(np.polyfit(np.log(f[m]), np.log(p[m]), 1)[0]), f[m], p[m]


def test_second_order_lwe_rms_correlation_and_psd_slope():
    """lwe.temporal_order=2, sigma = 100 nm, f_c = 2 Hz, dt = 1 ms, 32 x 50 s. Theory: RMS sigma,
    R(tau) = sigma^2 (1 + w0 tau) exp(-w0 tau), PSD 4 sigma^2 / (pi f_c) / (1 + (f/f_c)^2)^2, i.e. slope
    -4 at 10-50 f_c (the first-order model: -2). Statistical 1-sigma: 0.8 % on the RMS (correlation
    time 2 / w0), ~0.02 on the autocorrelation, ~0.03 on a slope over 20-100 Hz (~650 Welch bins);
    tolerances 3 %, 0.05, 0.15, and 5 % on the median PSD / theory there (measured 0.987, within 0.005,
    -4.00 and -1.97, 1.000)."""
    sig, fc, dt = 100e-9, 2.0, 1e-3
    a = L.coefficient_series(2, 50_000, 32, dt, sig, fc, np.random.default_rng(3))
    assert a.std() == pytest.approx(sig, rel=0.03)
    w0 = 2 * math.pi * fc
    z = a / a.std()
    for lag in (20, 80, 160, 300):
        r = float(np.mean(z[lag:] * z[:-lag]))
        assert r == pytest.approx((1 + w0 * lag * dt) * math.exp(-w0 * lag * dt), abs=0.05)
    slope, f, p = _welch_slope(a, dt, 20.0, 100.0)
    assert slope == pytest.approx(-4.0, abs=0.15)
    assert float(np.median(p / L.coefficient_psd(2, f, sig, fc))) == pytest.approx(1.0, rel=0.05)
    slope1, _, _ = _welch_slope(L.coefficient_series(1, 50_000, 32, dt, sig, fc, np.random.default_rng(3)),
                                dt, 20.0, 100.0)
    assert slope1 == pytest.approx(-2.0, abs=0.15)
    # stationary from t = 0 (4000 series: 1.1 %), the analytic PSD integrates to sigma^2, seeded
    a0 = L.coefficient_series(2, 2, 4000, dt, sig, fc, np.random.default_rng(4))
    assert a0[0].std() == pytest.approx(sig, rel=0.05) and a0[1].std() == pytest.approx(sig, rel=0.05)
    assert scipy.integrate.quad(lambda f: L.second_order_psd(f, sig, fc), 0, np.inf)[0] == pytest.approx(sig ** 2, rel=1e-6)
    np.testing.assert_array_equal(a, L.coefficient_series(2, 50_000, 32, dt, sig, fc, np.random.default_rng(3)))
    # order 1 is today's process, draw for draw
    np.testing.assert_array_equal(L.coefficient_series(1, 100, 4, dt, sig, fc, np.random.default_rng(5)),
                                  L.gauss_markov(100, 4, dt, sig, fc, np.random.default_rng(5)))


def test_second_order_lwe_is_smooth_and_exact_at_a_small_step():
    """A differentiable path: over one frame (f_c = 0.01 Hz at 4 kHz, u = w0 dt = 1.6e-5, a frozen
    pattern) the order-2 coefficient changes by 2 sigma^2 (1 - (1 + u) e^-u) ~ sigma^2 u^2 in variance
    (the exact R(dt); a rate of change of RMS w0 sigma), the order-1 one by 2 sigma^2 (1 - e^-u) ~ 2 sigma^2 u.
    20000 independent stationary starts: 1-sigma 1 % on each variance; tolerance 5 %."""
    sig, fc, dt = 1.0, 0.01, 1 / 4000.0
    u = 2 * math.pi * fc * dt
    for order, var_d in ((2, 2 * sig ** 2 * (-math.expm1(-u) - u * math.exp(-u))),
                         (1, 2 * sig ** 2 * -math.expm1(-u))):
        a = L.coefficient_series(order, 2, 20_000, dt, sig, fc, np.random.default_rng(6))
        assert float(np.mean((a[1] - a[0]) ** 2)) == pytest.approx(var_d, rel=0.05), order
        assert a[0].std() == pytest.approx(sig, rel=0.05)


def test_random_lwe_modes_reproducible_and_interpolated(pupil64):
    cfg = _cfg("lwe.modes=[{kind:petal,amplitude_m:2e-7,correlation_hz:5,terms:[piston,tip]},"
               "{kind:cooling,amplitude_m:1e-7,correlation_hz:1}]")
    a = _build(cfg, pupil64, None, 0.05, np.random.default_rng(7))[0]
    b = _build(cfg, pupil64, None, 0.05, np.random.default_rng(7))[0]
    c = _build(cfg, pupil64, None, 0.05, np.random.default_rng(8))[0]
    dt = 1 / 4000.0
    np.testing.assert_array_equal(a.opd_m(0.0), b.opd_m(0.0))
    assert not np.array_equal(a.opd_m(0.0).copy(), c.opd_m(0.0))
    assert a.coefficients_m.shape == (201 + 8, 12) and a.kinds == ["petal", "cooling"]
    assert a.mode_slices == [slice(0, 8), slice(8, 12)]
    o1, o2 = a.opd_m(10 * dt).copy(), a.opd_m(11 * dt).copy()
    np.testing.assert_allclose(a.opd_m(10.5 * dt), 0.5 * (o1 + o2), rtol=1e-5, atol=1e-13)
    assert np.std(a.opd_m(0.0)) > 1e-8                                   # present from t = 0
    with pytest.raises(ValueError, match="outside the generated span"):
        a.opd_m(1.0)


# --------------------------------------------------------------------------- vibration
def _vib(*peaks, psd_file=None, modes=(2, 3)):
    return VibrationConfig(enabled=True, psd_file=psd_file, psd_file_modes=list(modes),
                           peaks=[VibrationPeakConfig(frequency_hz=f, damping=z, rms_m=r, modes=list(m))
                                  for f, z, r, m in peaks])



def test_peak_psd_normalisation_and_maximum():
    for f0, z in ((20.0, 0.05), (73.0, 0.02), (150.0, 0.3)):
        assert scipy.integrate.quad(lambda f: V.peak_psd(f, f0, z, 1.0), 0, np.inf, limit=400)[0] == pytest.approx(1.0, rel=1e-6)
        f = np.linspace(0.5 * f0, 1.5 * f0, 200001)
        assert f[np.argmax(V.peak_psd(f, f0, z, 1.0))] == pytest.approx(f0 * math.sqrt(1 - 2 * z * z), abs=1e-4 * f0)


def test_vibration_modes_are_orthonormal_tip_tilt(pupil64):
    Z = V.zernike_modes(pupil64, [2, 3, 4, 5])
    w = pupil64.transmission / pupil64.transmission.sum()
    np.testing.assert_allclose((Z * w) @ Z.T, np.eye(4), atol=1e-12)
    x, y = np.asarray(pupil64.grid.x), np.asarray(pupil64.grid.y)
    assert np.corrcoef(Z[0][w > 0], x[w > 0])[0, 1] > 0.99 and np.corrcoef(Z[1][w > 0], y[w > 0])[0, 1] > 0.99


def test_vibration_rms_and_peak_frequency(pupil64):
    """40 Hz, zeta 0.1, 20 nm on tip and tilt (20 s at 1 kHz): RMS within 4 sigma of the realisation
    scatter (computed from the PSD, ~2.5 %); a 73 Hz, zeta 0.02 peak is found at 73 +- 1 Hz (Welch)."""
    dt = 1e-3
    vib = _vib((40.0, 0.1, 20e-9, (2, 3)))
    v = V.Vibration(vib, pupil64, 20.0, dt, np.random.default_rng(11))
    a = v.coefficients_m
    m = v.synthesis_samples
    df = 1 / (m * dt)
    s = V.vibration_psd(vib, np.arange(1, m // 2) * df, 2) * df
    expected, scatter = s.sum(), math.sqrt(np.sum(s ** 2))
    assert expected == pytest.approx(20e-9 ** 2, rel=1e-3)
    var = np.mean(a ** 2)                                                 # zero-mean process
    assert abs(var / expected - 1) < 4 * scatter / expected / math.sqrt(2) + 0.01
    # PSD peak frequency and level
    v2 = V.Vibration(_vib((73.0, 0.02, 10e-9, (2,))), pupil64, 20.0, dt, np.random.default_rng(12))
    f, pxx = scipy.signal.welch(v2.coefficients_m[:, 0], fs=1 / dt, nperseg=2048)
    assert f[np.argmax(pxx)] == pytest.approx(73.0 * math.sqrt(1 - 2 * 0.02 ** 2), abs=1.0)
    band = (f > 50) & (f < 100)
    assert np.sum(pxx[band]) * (f[1] - f[0]) == pytest.approx(10e-9 ** 2, rel=0.2)
    # OPD = coefficients x unit-RMS modes; seeded
    wn = pupil64.transmission / pupil64.transmission.sum()
    o = v.opd_m(0.5).astype(np.float64)
    assert math.sqrt(wn @ o ** 2) == pytest.approx(math.hypot(*v.coefficients_at(0.5)), rel=1e-5)
    v3 = V.Vibration(vib, pupil64, 20.0, dt, np.random.default_rng(11))
    np.testing.assert_array_equal(v3.coefficients_m, a)


def test_closed_loop_residual_matches_rejection_times_psd(pupil64):
    """Integrator (2 kHz, delay 2, gain 0.4) on the tip series: residual variance = int |E(f)|^2 S(f) df
    within 20 %. Peaks at 30 Hz (rejected) and 150 Hz (near the overshoot, |E| > 1)."""
    rate, d, g = 2000.0, 2, 0.4
    vib = _vib((30.0, 0.05, 20e-9, (2,)), (150.0, 0.05, 5e-9, (2,)))
    v = V.Vibration(vib, pupil64, 30.0, 1 / rate, np.random.default_rng(5))
    x = v.coefficients_m[:, 0]
    c = np.zeros(x.size + d)
    e = np.zeros(x.size)
    for k in range(x.size):                                                 # c_k acts on frame k
        e[k] = x[k] - c[k]
        c[k + 1] = c[k] + (g * e[k + 1 - d] if k + 1 - d >= 0 else 0.0)
    ctrl = Integrator(rate_hz=rate, delay_frames=d, gain=g)
    f = np.linspace(0, rate / 2, 400001)[1:]
    pred = np.trapezoid(np.abs(ctrl.rejection(f)) ** 2 * v.psd(f, 2), f)
    meas = np.mean(e[int(0.2 * rate):] ** 2)
    assert meas == pytest.approx(pred, rel=0.2)
    assert pred < 0.5 * np.mean(x ** 2)                                  # the loop does reject


def test_vibration_psd_file(tmp_path, pupil64):
    """A flat 1e-18 m^2/Hz band from 10 to 50 Hz: variance 4e-17 m^2 (6.3 nm RMS) on mode 4 only."""
    path = tmp_path / "psd.txt"
    path.write_text("# f [Hz], PSD [m^2/Hz]\n9.999, 0\n10, 1e-18\n50, 1e-18\n50.001, 0\n")
    vib = VibrationConfig(enabled=True, peaks=[], psd_file=str(path), psd_file_modes=[4])
    assert V.vibration_psd(vib, np.array([5.0, 30.0, 60.0]), 4).tolist() == [0.0, 1e-18, 0.0]
    assert V.vibration_psd(vib, np.array([30.0]), 2).tolist() == [0.0]
    v = V.Vibration(vib, pupil64, 20.0, 1e-3, np.random.default_rng(2))
    assert v.noll == [4]
    assert np.mean(v.coefficients_m ** 2) == pytest.approx(4e-17, rel=0.1)   # ~1600 bins: 2.5 % scatter
    with pytest.raises(FileNotFoundError):
        V.load_psd_file(str(tmp_path / "missing.txt"))


def test_build_disturbances_streams_are_independent(pupil64):
    lw = ["lwe.enabled=true", "lwe.modes=[{kind:petal,amplitude_m:1e-7,correlation_hz:3}]"]
    vb = ["vibration.enabled=true", "vibration.peaks=[{frequency_hz:20,damping:0.05,rms_m:1e-8,modes:[2,3]}]"]
    assert _build(compose([]), pupil64, None, 0.05, np.random.default_rng(1)) == []
    only = _build(compose(lw), pupil64, None, 0.05, np.random.default_rng(1))
    both = _build(compose(lw + vb), pupil64, None, 0.05, np.random.default_rng(1))
    assert len(only) == 1 and len(both) == 2 and isinstance(both[1], V.Vibration)
    np.testing.assert_array_equal(only[0].opd_m(0.02), both[0].opd_m(0.02))
    for dist in both:
        o = dist.opd_m(0.031)
        assert o.dtype == np.float32 and o.shape == (64 * 64,)


def test_modal_series_checks():
    with pytest.raises(ValueError, match="coefficients"):
        ModalSeries(np.zeros((2, 10)), np.zeros((5, 3)), 1e-3)
    s = ModalSeries(np.eye(3, 10), np.arange(12.0).reshape(4, 3), 0.5)
    np.testing.assert_allclose(s.coefficients_at(0.75), [4.5, 5.5, 6.5])
    np.testing.assert_allclose(s.coefficients_at(1.5), [9, 10, 11])
    with pytest.raises(ValueError):
        s.coefficients_at(-0.1)


# --------------------------------------------------------------------------- config
def test_disabled_blocks_do_not_change_the_run_identity():
    base = compose([])
    rid = run_id(base)
    assert "lwe" not in physics_dict(base) and "vibration" not in physics_dict(base)
    same = compose(["lwe.cooling_width_m=0.5", "lwe.modes=[{kind:cooling}]", "vibration.psd_file_modes=[2]",
                    "dm.n_dead_random=0", "dm.dead_value_m=0.0"])
    assert run_id(same) == rid
    assert run_id(_cfg(PETAL_100NM_Q0)) != rid
    assert run_id(_cfg(PETAL_100NM_Q0)) != run_id(_cfg(PETAL_100NM_Q0, "lwe.cooling_width_m=0.5"))
    assert run_id(_cfg(PETAL_100NM_Q0, "lwe.temporal_order=1")) == run_id(_cfg(PETAL_100NM_Q0))   # the default
    assert run_id(_cfg(PETAL_100NM_Q0, "lwe.temporal_order=2")) != run_id(_cfg(PETAL_100NM_Q0))
    assert run_id(compose(["vibration.enabled=true", "vibration.peaks=[{}]"])) != rid
    assert run_id(compose(["dm.n_dead_random=2"])) != rid
    assert run_id(compose(["dm.dead_value_m=1e-7", "dm.dead_actuators=[300]"])) != \
        run_id(compose(["dm.dead_actuators=[300]"]))


@pytest.mark.parametrize("override,needle", [
    (["lwe.enabled=true"], "at least one mode"),
    (["lwe.modes=[{kind:petals}]"], "kind"),
    (["lwe.modes=[{amplitude_m:2e-6}]"], "amplitude_m"),
    (["lwe.modes=[{},{},{},{}]"], "at most 3"),
    (["lwe.modes=[{quadrants:[0,4]}]"], "quadrants"),
    (["lwe.modes=[{terms:[piston,focus]}]"], "terms"),
    (["lwe.modes=[{correlation_hz:0}]"], "correlation_hz"),
    (["lwe.modes=[{static:true,quadrants:[0,1],weights:[1]}]"], "weights"),
    (["lwe.cooling_width_m=0"], "lwe.cooling_width_m"),
    (["lwe.temporal_order=3"], "lwe.temporal_order"),
    (["vibration.enabled=true"], "peaks or a psd_file"),
    (["vibration.peaks=[{damping:1.5}]"], "damping"),
    (["vibration.peaks=[{modes:[1]}]"], "Noll"),
    (["vibration.enabled=true", "vibration.psd_file=/nonexistent/psd.txt"], "no such file"),
    (["dm.dead_value_m=2e-6"], "dm.dead_value_m"),
    (["dm.dead_actuators=[1681]"], "dm.dead_actuators"),
    (["dm.n_dead_random=-1"], "dm.n_dead_random"),
])
def test_bad_disturbance_config_fails_naming_the_key(override, needle):
    with pytest.raises(ConfigError) as e:
        compose(override)
    assert needle in str(e.value)


def test_lwe_config_plain_roundtrip():
    c = to_plain(_cfg(PETAL_100NM_Q0))
    assert c["lwe"]["modes"][0] == {"kind": "petal", "amplitude_m": 1e-7, "correlation_hz": 2.0, "quadrants": [0],
                                     "terms": ["piston"], "spiders": [0, 1, 2, 3], "static": True, "weights": None}


def test_lwe_group_options_build(pupil64):
    h = HODM(pupil64, n_across=21)
    for name in ("petal", "smooth", "cooling"):
        cfg = compose([f"lwe={name}"])
        assert cfg.lwe.name == name and cfg.lwe.enabled
        (d,) = _build(cfg, pupil64, h, 0.02, np.random.default_rng(0))
        assert np.all(np.isfinite(d.opd_m(0.01))) and np.std(d.opd_m(0.01)) > 1e-9
    assert compose(["lwe=disabled"]).lwe.enabled is False


def test_lwe_grid_expands_and_off_points_keep_their_run_ids():
    """conf/grid/lwe.yaml: 3 LWE modes x (p10, p50, p50 without atmosphere) x 2 rates x 3 B-WFS = 54;
    an LWE-off point is the plain config's run; the no-atmosphere points are the LWE-only ones."""
    plan = expand(["grid=lwe"])
    assert len(plan.points) == 54 and len({p.run_id for p in plan.points}) == 54
    off = [p for p in plan.points if "lwe=disabled" in p.label]
    assert len(off) == 18
    p = next(q for q in off if "condition=p10" in q.label and "rate_hz=2000.0" in q.label
             and "type=zernike" in q.label and "phase_shift_rad=1.57" in q.label)
    plain = compose(["condition=p10", "xao.rate_hz=2000.0", "xao.bwfs.phase_shift_rad=1.5707963267948966",
                     "airmass=1.25"])
    assert p.run_id == run_id(plain)
    calm = [q for q in plan.points if q.config["atmosphere"]["enabled"] is False]
    assert len(calm) == 18 and all(q.coords["condition"] == "p50" and q.coords["atmosphere_enabled"] is False
                                   for q in calm)
    assert {q.coords["lwe"] for q in calm} == {"disabled", "petal", "cooling"}
    q = next(q for q in calm if q.coords["lwe"] == "petal" and q.coords["rate_hz"] == 4000.0
             and q.coords["xao_bwfs_type"] == "pyramid")
    assert q.run_id == run_id(compose(["lwe=petal", "condition=p50", "atmosphere.enabled=false", "airmass=1.25",
                                       "xao.bwfs.type=pyramid"]))


def test_lwe_bwfs_grid_expands_the_bwfs_variants():
    """conf/grid/lwe_bwfs.yaml: petal, p50, 2 kHz x 3 B-WFS x (modes 1-50, 1-100) x (gate 0.3, off) = 12;
    its 100-mode gate-on points are the lwe grid's (same run ids)."""
    plan = expand(["grid=lwe_bwfs"])
    assert len(plan.points) == 12 and len({p.run_id for p in plan.points}) == 12
    cfgs = [p.config for p in plan.points]
    assert all(c["lwe"]["name"] == "petal" and c["condition"]["name"] == "p50" and c["xao"]["rate_hz"] == 2000.0
               and c["airmass"] == 1.25 for c in cfgs)
    combos = {(c["xao"]["bwfs"]["type"], round(c["xao"]["bwfs"]["phase_shift_rad"], 4), c["xao"]["bwfs"]["last_mode"],
               c["xao"]["bwfs"]["min_optical_gain"]) for c in cfgs}
    assert combos == {(t, ph, m, g) for t, ph in (("zernike", 0.3927), ("zernike", 1.5708), ("pyramid", 0.3927))
                      for m in (50, 100) for g in (0.3, 0.0)}
    assert {"xao_bwfs_last_mode", "xao_bwfs_min_optical_gain"} <= set(plan.points[0].coords)
    lwe_ids = {p.run_id for p in expand(["grid=lwe"]).points}
    shared = [p for p in plan.points if p.run_id in lwe_ids]
    assert len(shared) == 3 and all(p.config["xao"]["bwfs"]["last_mode"] == 100
                                    and p.config["xao"]["bwfs"]["min_optical_gain"] == 0.3 for p in shared)
