"""Fourier-model control laws (ristretto_grid.fourier.control) against theory."""
from __future__ import annotations

import numpy as np
import pytest

from scipy.signal import lfilter

from ristretto_grid.config import compose, to_plain
from ristretto_grid import servo
from ristretto_grid.fourier import control as fctl
from ristretto_grid.fourier.model import FourierModel


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path / "cache"))


def _model(*ov):
    return FourierModel(to_plain(compose(["piaan.enabled=false", "condition=p50", *ov])))


def _sn(model):
    """(servo + noise) PSD summed over the wavelength-independent part, and the terms."""
    t = model.psd_terms()
    return t["servo_lag"][0] + t["noise"][0], t


def test_delay_compensated_noise_gain_and_rejection():
    for g, leak in ((0.3, 0.0), (2.0, 0.01), (50.0, 0.0)):
        c = servo.DelayCompensated(4000.0, g, leak)
        # H_0 = g / (1 + g - (1 - leak) z^-1): impulse response sum of squares
        h = lfilter([g / (1 + g)], [1.0, -(1 - leak) / (1 + g)], np.r_[1.0, np.zeros(5000)])
        assert c.noise_gain == pytest.approx(np.sum(h * h), rel=1e-9)
        # |E_0| <= |E_1| of the same gain at every frequency (the delay only hurts), leak 0
        f = np.linspace(1, 2000, 200)
        if leak == 0 and g < 2:
            assert np.all(np.abs(c.rejection(f)) <= np.abs(servo.rejection(f / 4000.0, g, 1)) + 1e-12)
    assert servo.DelayCompensated(4000.0, 1e3).noise_gain == pytest.approx(1.0, rel=2e-3)   # g -> inf: no averaging


@pytest.mark.parametrize("xao", ["goal", "baseline"])
def test_optimized_gains_minimise_servo_plus_noise(xao):
    # Per spatial frequency the optimized gain minimises servo + noise: the total is below the
    # fixed gain's (1.0 at d=1 is on the grid; 0.4 at d=2 within 16 % of a grid point).
    fixed, _ = _sn(_model(f"xao={xao}"))
    m = _model(f"xao={xao}", "xao.gain_mode=optimized")
    opt, _ = _sn(m)
    assert opt.sum() < fixed.sum()
    assert np.all(opt <= fixed * 1.02 + 1e-40)
    cap = servo.max_stable_gain(int(m.c.xao.delay_frames)) / 2.0
    for dom, gains in m.control_map:
        assert np.all(gains <= cap * (1 + 1e-12)) and np.all(gains > 0)
    assert m.stable()[0]


def test_predictive_bound_below_optimized_integrator():
    for xao in ("goal", "baseline"):
        opt, _ = _sn(_model(f"xao={xao}", "xao.gain_mode=optimized"))
        pred, _ = _sn(_model(f"xao={xao}", "xao.controller=predictive"))
        assert pred.sum() < opt.sum()
    # no noise: an ideal predictor leaves < 1 % of the integrator's servo-lag variance
    _, tf = _sn(_model("xao=baseline", "noise.enabled=false"))
    _, tp = _sn(_model("xao=baseline", "noise.enabled=false", "xao.controller=predictive"))
    assert tp["servo_lag"].sum() < 0.01 * tf["servo_lag"].sum()


def test_fourier_gain_falls_with_snr():
    # R-WFS flux / 100: lower optimized gains; and per mode the gain falls with the mode index
    # (turbulence ~ k^-11/3 against a ~flat noise PSD).
    m_hi = _model("xao=goal", "xao.gain_mode=optimized", "xao.bwfs.enabled=false")
    m_lo = _model("xao=goal", "xao.gain_mode=optimized", "xao.bwfs.enabled=false",
                  "xao.rwfs.detector.flux_photons_per_ms=4100")
    m_hi.psd_terms()
    m_lo.psd_terms()
    g_hi = fctl.mode_gains(m_hi)["rwfs"]
    g_lo = fctl.mode_gains(m_lo)["rwfs"]
    assert g_hi.shape == (int(m_hi.c.fidelity.n_modes),)
    ok = np.isfinite(g_hi) & np.isfinite(g_lo)
    assert ok.sum() > 0.9 * g_hi.size
    assert np.median(g_lo[ok]) < np.median(g_hi[ok])
    assert np.nanmedian(g_hi[500:]) < np.nanmedian(g_hi[20:100])


def test_unstable_fixed_gain_diverges_optimized_does_not():
    bad = _model("xao=baseline", "xao.gain=1.1")
    assert not bad.stable()[0]
    assert _model("xao=baseline", "xao.gain=1.1", "xao.gain_mode=optimized").stable()[0]


def test_fixed_integrator_unchanged():
    m = _model("xao=goal")
    assert not fctl.is_adaptive(m.c.xao)
    groups = [(np.ones((2, 2), bool), None, m.ctrl_r)]
    assert fctl.expand_groups(m, groups, np.zeros((2, 2))) is groups


def test_integrator_servo_real_form_equals_the_complex_rejection():
    """The optimiser's real-arithmetic servo sum equals sum_l w_l |E(f_l)|^2 of the complex form
    to 1e-12, for delays 1-3 and a leak; any other set of laws falls back (None)."""
    rng = np.random.default_rng(3)
    f_l = [rng.uniform(-900.0, 900.0, 50) for _ in range(3)]
    w = [0.5, 0.3, 0.2]
    for d, leak in ((1, 0.0), (2, 0.0), (3, 0.02)):
        laws = [servo.Integrator(3000.0, d, g, leak) for g in (0.05, 0.4, 0.9)]
        f = fctl._integrator_servo(laws, w, f_l)
        for law in laws:
            ref = sum(wl * np.abs(law.rejection(x)) ** 2 for wl, x in zip(w, f_l))
            np.testing.assert_allclose(f(law.gain), ref, rtol=1e-12, atol=0)
    assert fctl._integrator_servo([servo.DelayCompensated(3000.0, 0.5)], w, f_l) is None
    mixed = [servo.Integrator(3000.0, 1, 0.5), servo.Integrator(3000.0, 2, 0.5)]
    assert fctl._integrator_servo(mixed, w, f_l) is None
