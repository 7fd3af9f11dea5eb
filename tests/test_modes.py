"""Tests of the modal bases (ristretto_grid.optics.modes): KL basis, petal modes, low-order filter."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.special

from ristretto_grid.optics import modes as M
from ristretto_grid.optics.dm import HODM
from ristretto_grid.optics.pupil import make_pupil
from fft_screens import fft_screens

L0 = 20.0


# fixture pupil32: tests/conftest.py


@pytest.fixture(scope="module")
def hodm13(pupil32):
    return HODM(pupil32, n_across=13)


@pytest.fixture(scope="module")
def kl64(pupil32, hodm13):
    """All piston-free modes of a 13 x 13 HODM on 32 px, built in float64 (no disk cache)."""
    return M.kl_basis(pupil32, hodm13, hodm13.n_act - 1, L0, dtype=np.float64, cache=False)


def _gram(modes, w):
    m = np.asarray(modes, dtype=np.float64)
    return (m * w) @ m.T / w.sum()


# --------------------------------------------------------------------------- von Karman
def test_von_karman_structure_function_and_variance():
    # Kolmogorov limit (r << L0): D(r) = 6.88 (r/r0)^(5/3); first correction ~ (r/L0)^(1/3)
    r = np.array([0.05, 0.2, 1.0])
    C = M.von_karman_covariance(np.r_[0.0, r], 0.15, 1e6)
    D = 2 * (C[0] - C[1:])
    np.testing.assert_allclose(D, 6.8839 * (r / 0.15) ** (5 / 3), rtol=0.02)
    # variance = int PSD = 0.022896 * 2 pi * (3/5) (L0/r0)^(5/3) (PSD 0.022896 r0^-5/3 (f^2+L0^-2)^-11/6)
    k = scipy.special.gamma(11 / 6) ** 2 / (2 * np.pi ** (11 / 3)) * (24 / 5 * scipy.special.gamma(6 / 5)) ** (5 / 6)
    assert k == pytest.approx(0.022896, rel=1e-4)
    var = M.von_karman_covariance(np.array([0.0]), 0.1, 20.0)[0]
    assert var == pytest.approx(k * 2 * np.pi * 0.6 * (20.0 / 0.1) ** (5 / 3), rel=1e-10)


# --------------------------------------------------------------------------- KL basis
def test_kl_orthonormal_piston_free_decreasing(pupil32, hodm13, kl64):
    w = pupil32.transmission
    G = _gram(kl64.modes, w)
    assert np.max(np.abs(G - np.eye(kl64.n_modes))) < 1e-6      # float64 build
    assert np.max(np.abs(kl64.modes @ w / w.sum())) < 1e-10      # piston-free
    assert np.all(np.diff(kl64.variances) <= 0) and kl64.variances[-1] > 0
    # modes reproduced by the DM: 2 IF @ m2c
    rec = 2.0 * (hodm13.influence.astype(np.float64) @ kl64.m2c).T
    assert np.max(np.abs(rec - kl64.modes)) < 1e-10 * np.max(np.abs(kl64.modes))
    # tip and tilt first: a nearly degenerate pair (the 101 deg spiders break the x/y
    # symmetry of the VLT pupil: within 1 %)
    assert kl64.variances[0] == pytest.approx(kl64.variances[1], rel=1e-2)
    assert kl64.variances[1] > 2 * kl64.variances[2]


def test_kl_float32_storage(pupil32, hodm13):
    kl = M.kl_basis(pupil32, hodm13, 100, L0, cache=False)
    assert kl.modes.dtype == np.float32 and kl.modes.shape == (100, 32 * 32)
    assert kl.m2c.shape == (hodm13.n_act, 100)
    w = pupil32.transmission
    # float32 storage: orthonormal to 1e-6 (float32 rounding of unit-RMS maps)
    assert np.max(np.abs(_gram(kl.modes, w) - np.eye(100))) < 1e-6
    # the float32 DM application reproduces the modes to float32 rounding
    rec = hodm13.opd_m(kl.m2c.T)
    assert np.max(np.abs(rec - kl.modes)) < 1e-5 * np.max(np.abs(kl.modes))
    # coefficients of a sum of modes are the mode amplitudes (orthonormality, m OPD RMS)
    a = np.linspace(1e-8, 5e-8, 100)
    np.testing.assert_allclose(kl.coefficients(a @ kl.modes.astype(np.float64)), a, rtol=1e-5, atol=1e-14)


def test_kl_diagonalises_exact_pixel_covariance(pupil32, kl64):
    # The FFT-convolution covariance must equal the dense pixel covariance (32 px: small).
    w = pupil32.transmission
    idx = np.nonzero(w > 0)[0]
    x, y = pupil32.grid.x[idx], pupil32.grid.y[idx]
    C = M.von_karman_covariance(np.hypot(x[:, None] - x, y[:, None] - y), 1.0, L0)
    mw = kl64.modes[:, idx] * w[idx]
    Cm = mw @ C @ mw.T / w.sum() ** 2
    np.testing.assert_allclose(np.diag(Cm), kl64.variances, rtol=1e-8)
    off = Cm - np.diag(np.diag(Cm))
    assert np.max(np.abs(off)) < 1e-9 * kl64.variances[0]

def test_kl_variances_match_random_screens(pupil32, kl64):
    # Independent check of the statistics: FFT screens from the von Karman PSD (64 m periodic
    # grid >> L0), projected on the modes. 600 screens: per-mode relative error sqrt(2/600)
    # = 6 %, so bins of >= 8 modes within 10 % (tip-tilt pair: 15 %). The last bin stops at
    # half the modes: near the DM cut-off the pixel-band-limited screens lack the aliased
    # power of point samples.
    rng = np.random.default_rng(0)
    ph = fft_screens(32, 8.0, 1.0, L0, 300, rng, pad=8)
    v = np.mean(kl64.coefficients(ph) ** 2, axis=0)
    r = v / kl64.variances
    assert r[0:2].mean() == pytest.approx(1.0, abs=0.15)
    for s in (slice(2, 10), slice(10, 40), slice(40, kl64.n_modes // 2)):
        assert r[s].mean() == pytest.approx(1.0, abs=0.10), (s, r[s].mean())


def test_kl_outer_scale_trend(pupil32, hodm13):
    # Von Karman: a finite L0 removes low-order power first (tip-tilt most), high orders
    # (scales << L0) hardly change.
    a = M.kl_basis(pupil32, hodm13, 100, 20.0, cache=False).variances
    b = M.kl_basis(pupil32, hodm13, 100, 1e4, cache=False).variances
    ratio = a / b
    assert ratio[0] < 0.3 and ratio[:10].mean() < ratio[50:].mean() < 1.0
    assert ratio[90:].mean() > 0.9


# --------------------------------------------------------------------------- petal
def test_petal_modes(pupil32):
    pm = M.petal_modes(pupil32)
    w = pupil32.transmission
    assert pm.shape == (3, 32 * 32)
    np.testing.assert_allclose(_gram(pm, w), np.eye(3), atol=1e-12)
    assert np.max(np.abs(pm @ w / w.sum())) < 1e-12
    # constant on each quadrant (pixels fully inside one quadrant)
    for seg in pupil32.segments:
        full = seg > 0.999
        assert np.allclose(pm[:, full], pm[:, full][:, :1], atol=1e-12)


def test_kl_with_petal(pupil32):
    pupil = make_pupil(48)
    dm = HODM(pupil, n_across=17)
    kl = M.kl_basis(pupil, dm, 150, L0, petal=True, dtype=np.float64, cache=False)
    w = pupil.transmission
    assert kl.n_modes == 153 and kl.n_petal == 3
    assert np.max(np.abs(_gram(kl.modes, w) - np.eye(153))) < 1e-6
    assert np.max(np.abs(kl.modes @ w / w.sum())) < 1e-10
    # the DM-fitted petal modes span (nearly) the pure petal modes: overlap singular values.
    # Not 1: the 4 cm spider step is below the DM resolution (0.5 m pitch).
    ov = np.linalg.svd(_gram(np.r_[kl.modes[kl.petal_slice], M.petal_modes(pupil)], w)[:3, 3:])[1]
    assert np.all(ov > 0.95)


# --------------------------------------------------------------------------- low-order filter
def test_low_order_filter(pupil32):
    lo = M.low_order_filter(pupil32, cycles=3)
    x = pupil32.grid.x / 8.0
    w = pupil32.transmission

    def rms(p):
        p = p - np.sum(w * p) / w.sum()
        return np.sqrt(np.sum(w ** 2 * p ** 2) / np.sum(w ** 2))

    low, high = np.cos(2 * np.pi * 1 * x), np.cos(2 * np.pi * 10 * x)
    assert lo.rms(low) > 0.9 * rms(low)          # 1 cycle/pupil: mostly inside (pupil edge spreads it)
    assert lo.rms(high) < 0.05 * rms(high)       # 10 cycles/pupil: outside
    assert lo.rms(low + 3.0) == pytest.approx(lo.rms(low), rel=1e-12)   # piston-blind
    # Parseval: a filter wider than the grid band keeps everything
    np.testing.assert_allclose(M.low_order_filter(pupil32, cycles=1e3).rms(low + high), rms(low + high), rtol=1e-10)
    # batched and map outputs
    both = np.array([low, high])
    np.testing.assert_allclose(lo.rms(both), [lo.rms(low), lo.rms(high)], rtol=1e-12)
    assert lo(low).shape == low.shape


# --------------------------------------------------------------------------- cache
def test_kl_cache_reuse(pupil32, hodm13, tmp_path, monkeypatch):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path))
    monkeypatch.delenv("RISTRETTO_NO_CACHE", raising=False)
    calls = []
    real = M._build_kl

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(M, "_build_kl", counting)
    a = M.kl_basis(pupil32, hodm13, 80, L0)
    b = M.kl_basis(pupil32, hodm13, 80, L0)
    assert len(calls) == 1                       # second call loaded from disk
    assert len(list(tmp_path.glob("kl-*.npz"))) == 1
    np.testing.assert_array_equal(a.modes, b.modes)
    np.testing.assert_array_equal(a.m2c, b.m2c)
    assert a.key == b.key == b.cache_key
    assert a.build_s > 0 and b.build_s == 0.0
    # a different input is a different artefact
    M.kl_basis(pupil32, hodm13, 80, 30.0)
    assert len(calls) == 2 and len(list(tmp_path.glob("kl-*.npz"))) == 2


def test_bench_kl_quick():
    # smoke test: the benchmark runs; its speed is measured by the benchmarks, not asserted
    t = M.bench_kl("quick")
    assert isinstance(t, float)


@pytest.mark.slow
def test_kl_paper_size_time(tmp_path, monkeypatch):
    # Brief: paper fidelity (120 px, 41 x 41, 1200 modes) in <= 60 s; a timing, so `slow`
    # keeps it out of the default suite.
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path))
    t = M.bench_kl("paper")
    assert t < 60
