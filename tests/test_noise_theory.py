"""Noise propagation through the closed loop against theory (SPEC section 9).

The end-to-end loop runs on a static flat wavefront (``atmosphere.enabled=false``) with photon,
excess and read noise on; its residual per KL mode (sampled every 5 ms, the record's
``mode_residual_var``) is compared with :mod:`ristretto_grid.control.noise_theory`: the
measurement-noise variance ``R C_s R^T`` of the calibrated sensor and detector times the
integrator's noise gain ``sum h_k^2`` for the delay and gain. Tolerance 30 % (the requirement's) per
mode bin; the bins hold >= 500 samples (statistical error <= 6 %).

Switched off to isolate the noise propagation: optical-gain compensation (its gains are 1 on a
flat wavefront anyway), the modulated bootstrap (starts flat), and, except in one case, the LODM:
its 500 Hz offload is a second integrator on KL modes 1-20 (``noise_theory.noise_gain_with_offload``:
x1.4 on the noise gain at 2 kHz / delay 2 / gain 0.5; measured 1.2-1.6 x the single-loop noise
variance on modes 1-30 with the pi/8 B-WFS).

What the theory does not contain and the tests add: the second-order response of the sensor to
the noise residual itself, whose mean shifts the zero point of some low-order modes (the
integrator keeps ``-bias`` as a static residual): :func:`noise_theory.nonlinear_bias_m`. For the
unmodulated pyramid at 4 kHz it is 0.26-0.31 x the noise variance on KL modes 4-10 (measured
0.31 in the loop, predicted 0.26), < 0.03 elsewhere, and it scales as 1/N relative to the noise.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from ristretto_grid import servo
from ristretto_grid.config import as_structured, compose
from ristretto_grid.control import noise_theory as nt
from ristretto_grid.control.loop import Loop
from ristretto_grid.instrument import Instrument
from ristretto_grid.wfs.detector import Detector

BASE0 = ["fidelity=quick", "atmosphere.enabled=false", "noise.enabled=true", "piaan.enabled=false",
         "xao.optical_gain=none", "xao.bootstrap_modulation_lod=0"]
BASE = BASE0 + ["dm.lodm_enabled=false"]
BINS = (1, 11, 101, 401)          # 1-based first modes: 1-10, 11-100, 101-400, 401-1000
TOL = 0.30


# ------------------------------------------------------------------------------ integrator
def noise_gain_closed_form(gain: float, delay_frames: int) -> float:
    """Oracle: ``sum h_k^2`` of the integrator's closed-loop noise transfer (no leak), d = 1 or 2,
    from the variance of the AR(1) and AR(2) processes. Raises ValueError for other delays or an
    unstable loop (``g`` outside (0, 2) for d = 1, outside (0, 1) for d = 2)."""
    g, d = float(gain), int(delay_frames)
    if d == 1:
        if not 0 < g < 2:
            raise ValueError(f"gain {g} with delay 1 is unstable (stable for 0 < g < 2)")
        return g / (2.0 - g)
    if d == 2:
        if not 0 < g < 1:
            raise ValueError(f"gain {g} with delay 2 is unstable (stable for 0 < g < 1)")
        return g * (1.0 + g) / ((1.0 - g) * (2.0 + g))
    raise ValueError(f"closed form only for delay 1 or 2, got {d}")


@pytest.mark.parametrize("d,g", [(1, 0.2), (1, 0.5), (1, 1.0), (1, 1.5), (2, 0.2), (2, 0.4), (2, 0.5), (2, 0.8)])
def test_noise_gain_closed_form(d, g):
    assert noise_gain_closed_form(g, d) == pytest.approx(servo.noise_gain(g, d), rel=1e-9)


def test_noise_gain_values_and_errors():
    assert noise_gain_closed_form(1.0, 1) == 1.0           # residual = last measurement
    assert noise_gain_closed_form(0.4, 2) == pytest.approx(0.56 / 1.44)
    with pytest.raises(ValueError):
        noise_gain_closed_form(1.0, 2)                       # unstable
    with pytest.raises(ValueError):
        noise_gain_closed_form(0.5, 3)
    assert math.isinf(servo.noise_gain(1.0, 2))


def test_noise_gain_with_offload():
    # no offload gain: the plain integrator; the offload (500 Hz, gain 0.3, 1 ms linear rise) adds
    # a second integrator that raises the noise gain most at 2 kHz / delay 2 (0.60 -> 0.84 at g 0.5)
    for rate, d, g in ((2000, 2, 0.5), (4000, 1, 1.0)):
        every = rate // 500
        assert nt.noise_gain_with_offload(g, d, rate, every, 0.0, 1e-3) == pytest.approx(servo.noise_gain(g, d), rel=1e-9)
    assert nt.noise_gain_with_offload(0.5, 2, 2000, 4, 0.3, 1e-3) == pytest.approx(0.84, abs=0.01)
    assert nt.noise_gain_with_offload(1.0, 1, 4000, 8, 0.3, 1e-3) == pytest.approx(1.022, abs=0.005)


# ------------------------------------------------------------------------------ measurement noise
@pytest.mark.parametrize("sensor", ["rwfs", "bwfs"])
def test_measurement_noise_matches_detector_monte_carlo(sensor):
    """R C_s R^T against noisy reads of the flat-wavefront image through the real detector and
    signal normalisation (400 frames: statistical error ~2-7 % per bin); and 1/N scaling."""
    cfg = compose(BASE + ["xao=baseline"])
    c = as_structured(cfg)
    inst = Instrument.build(cfg)
    wfs, R, dc = ((inst.rwfs.sensor, inst.rwfs.reconstructor, c.xao.rwfs.detector) if sensor == "rwfs"
                  else (inst.bwfs.sensor, inst.bwfs.reconstructor, c.xao.bwfs.detector))
    det = Detector.from_config(dc, 1 / 2000.0, np.random.default_rng(3), True, pixels=wfs.valid_index)
    th = nt.wfs_modal_noise_variance_m2(wfs, R, det)
    img = wfs.image(np.zeros(inst.pupil.n_px ** 2), windows_only=True)
    R64 = R.astype(np.float64)
    acc = np.zeros(R.shape[0])
    for _ in range(400):
        m = R64 @ wfs.signal(det.read(img)).astype(np.float64)
        acc += m * m
    mc = acc / 400
    for b in nt.mode_bins(R.shape[0], (1, 4, 11, 31, 101, 401)):
        assert mc[b].mean() / th[b].mean() == pytest.approx(1.0, abs=0.15 if b.stop - b.start < 10 else 0.08), b
    # SPEC 9: photon-noise variance ~ 1/N (read noise off)
    v1 = nt.modal_noise_variance_m2(R, img, wfs.valid_index, 1e4, 1.3, 0.0)
    v2 = nt.modal_noise_variance_m2(R, img, wfs.valid_index, 4e4, 1.3, 0.0)
    np.testing.assert_allclose(v1 / v2, 4.0, rtol=1e-12)


# ------------------------------------------------------------------------------ closed loop
def _closed_loop(over, monkeypatch, lodm=False):
    cfg = compose((BASE0 if lodm else BASE) + list(over))
    c = as_structured(cfg)
    inst = Instrument.build(cfg)
    samples = []
    orig = inst.projection.coefficients_fast

    def record(opd):
        b = orig(opd)
        samples.append(np.array(b, dtype=np.float64))
        return b

    monkeypatch.setattr(inst.projection, "coefficients_fast", record)
    out = Loop.from_config(inst, c, float(c.duration_s)).run()
    S = np.array(samples)
    # the samples are the loop's own modal projections: the record's mode_residual_var
    np.testing.assert_allclose((S ** 2).mean(axis=0) * 1e18, out["mode_residual_var"], rtol=1e-4)
    return inst, cfg, out, S


# (overrides, the second-order offset is computed: only where it is not negligible - measured
# mean^2 / noise variance <= 0.02 in every bin of the other cases)
CASES = {
    # R-WFS alone: unmodulated 3-sided pyramid, 1600 nm, 4.1e5 ph/ms
    "pyramid-goal": (["xao=goal", "xao.bwfs.enabled=false", "duration_s=0.3"], True),          # 4 kHz, d 1, g 1
    "pyramid-baseline": (["xao=baseline", "xao.bwfs.enabled=false", "duration_s=0.4"], False),  # 2 kHz, d 2, g 0.4
    # Zernike B-WFS (925 nm, 1.3e5 ph/ms, gain 0.5) on modes 1-100 after t_switch, pyramid on the rest
    # ... with the LODM and its offload (modes 1-20: noise_theory.noise_gain_with_offload); measured
    # 0.83-1.12 per bin, 1.2-1.6 on modes 1-30 against the plain integrator's noise gain
    "zernike-pi8-baseline-lodm": (["xao=baseline", "xao.t_switch_s=0.02", "duration_s=0.35"], False),
    "zernike-pi2-baseline": (["xao=baseline", "xao.t_switch_s=0.02", "duration_s=0.35",
                              "xao.bwfs.phase_shift_rad=1.5707963267948966"], False),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_closed_loop_noise_residual_per_mode(case, monkeypatch):
    over, with_bias = CASES[case]
    inst, cfg, out, S = _closed_loop(over, monkeypatch, lodm=case.endswith("-lodm"))
    th = nt.instrument_noise_residual(inst, cfg)["var_m2"]
    bias = nt.instrument_nonlinear_bias(inst, cfg, th, n_samples=48) if with_bias else np.zeros_like(th)
    var = S.var(axis=0)
    msq = (S ** 2).mean(axis=0)
    for b in nt.mode_bins(inst.n_modes, BINS):
        # the fluctuation: linear noise propagation
        assert var[b].mean() / th[b].mean() == pytest.approx(1.0, abs=TOL), (case, b, var[b].mean() / th[b].mean())
        # the mean square (the record's mode_residual_var): plus the static second-order offset
        pred = th[b].mean() + (bias[b] ** 2).mean()
        assert msq[b].mean() / pred == pytest.approx(1.0, abs=TOL), (case, b, msq[b].mean() / pred)
    # the loop's own low-order residual (3 cycles per pupil, 1 ms time series)
    w = nt.low_order_weights(inst)
    lo_th = math.sqrt(float(np.sum((th + bias ** 2) * w)))
    assert out["wfe_low_order_nm"] * 1e-9 / lo_th == pytest.approx(1.0, abs=0.15), (out["wfe_low_order_nm"], lo_th)


def test_bwfs_noise_dominates_low_orders_at_proxima_flux():
    """With noise on, the pi/8 B-WFS makes modes 1-100 worse than the pyramid would.
    Per-mode noise residual at 2 kHz / delay 2, flat wavefront (theory, checked above): pi/8
    Zernike (gain 0.5) 1.6 nm against 0.37 nm for the pyramid on the same modes (gain 0.4); the
    sensitivities s^2: pi/8 0.08-0.13, pyramid 1.05-1.5."""
    cfg = compose(BASE + ["xao=baseline"])
    inst = Instrument.build(cfg)
    th = nt.instrument_noise_residual(inst, cfg)
    r = th["meas_rwfs_m2"][:100] * th["noise_gain_rwfs"]
    b = th["var_m2"][:100]
    assert 10 < b.mean() / r.mean() < 30
    c = as_structured(cfg)
    s2_b = nt.modal_sensitivity2(nt.modal_noise_variance_m2(inst.bwfs.reconstructor, inst.bwfs.sensor.reference, inst.bwfs.sensor.valid_index,
                                                            1e5, 1.0, 0.0), inst.bwfs.wavelength_m, 1e5)
    s2_r = nt.modal_sensitivity2(nt.modal_noise_variance_m2(inst.rwfs.reconstructor, inst.rwfs.sensor.reference, inst.rwfs.sensor.valid_index,
                                                            1e5, 1.0, 0.0), inst.rwfs.wavelength_m, 1e5)
    assert 0.06 < s2_b[:100].mean() < 0.16 and 1.0 < s2_r[:100].mean() < 1.8
    assert c.xao.bwfs.detector.flux_photons_per_ms < c.xao.rwfs.detector.flux_photons_per_ms


def test_spec9_anchor_unmodulated_pyramid():
    """SPEC 9: ~4e3 photo-electrons per frame for <= 10 nm RMS within 3 cycles per pupil
    (unmodulated pyramid, read noise negligible, a factor-2 anchor). From the calibrated 3-sided
    pyramid at quick sampling: 3.8e3 with F = 1 at delay 2 / gain 0.4 (noise gain 0.389);
    5.6e3 with F = 1.3 and 0.3 e- read noise; 1.35e4 at delay 1 / gain 1 (noise gain 1)."""
    cfg = compose(BASE + ["xao=baseline", "xao.bwfs.enabled=false"])
    inst = Instrument.build(cfg)
    n_ideal = nt.photons_for_low_order_rms(inst, cfg, 10e-9, gain=0.4, delay_frames=2,
                                           read_noise_e=0.0, excess_noise_factor=1.0)
    assert 2e3 < n_ideal < 8e3, n_ideal
    n_det = nt.photons_for_low_order_rms(inst, cfg, 10e-9, gain=0.4, delay_frames=2)
    n_goal = nt.photons_for_low_order_rms(inst, cfg, 10e-9, gain=1.0, delay_frames=1,
                                          read_noise_e=0.0, excess_noise_factor=1.0)
    # F multiplies the photon variance (the read noise adds a few %); without read noise the
    # photon count scales as the noise gain (1 / 0.389 from delay 2 / gain 0.4 to delay 1 / gain 1)
    assert n_det / n_ideal == pytest.approx(1.3, rel=0.15)
    assert n_goal / n_ideal == pytest.approx(1.0 / noise_gain_closed_form(0.4, 2), rel=1e-4)
