"""Analytic propagation of WFS detector noise through the closed loop.

The noise-only residual of the loop on a static flat wavefront, per KL mode, from the
calibrated sensor and the integrator - the theory the end-to-end loop is checked against
(``tests/test_noise_theory.py``) and the SPEC section 9 flux anchor.

Measurement noise per mode
--------------------------
The detector (:mod:`ristretto_grid.wfs.detector`) reads pixel ``j`` of the valid pixels with
``lam_j = N I_j`` expected photo-electrons (``N`` photons per frame after the duty cycle,
``I_j`` the noiseless image at the operating point, the flat-wavefront reference): variance
``v_j = F lam_j + sigma_ro^2`` electrons^2, independent between pixels. The signal is
``s = n_sig e / sum(e) - r`` (:mod:`ristretto_grid.wfs.base`), linearised around the
reference: ``ds = (n_sig / E) (I - p 1^T) de`` with ``E = sum lam``, ``p = lam / E`` (the
per-frame flux normalisation removes the common flux fluctuation). The modal estimate is
``R s``, so the measurement-noise covariance is ``R C_s R^T`` and its diagonal

    sigma_i^2 = (n_sig / E)^2 sum_j (R_ij - (R p)_i)^2 v_j       [m^2 OPD, per frame].

In the photon-noise limit ``sigma_i^2 ~ F / N``: the 1/N_photons scaling of SPEC section 9.
The sensitivity per mode in the convention of :mod:`ristretto_grid.fourier.terms`
(Chambouleyron et al. 2023: a mode of unit RMS phase measured with N photons has noise
variance ``1 / (N s^2)`` rad^2) is ``s_i^2 = (lambda / 2 pi)^2 F / (N sigma_i^2)`` without read
noise (:func:`modal_sensitivity2`).

Closed-loop noise transfer
--------------------------
Modal integrator with delay ``d`` (:mod:`ristretto_grid.control.loop`: the state ``a_k``
computed in frame k is applied from frame k+d), flat wavefront, measurement ``r_k + n_k``
with the residual ``r_k = -a_{k-d}``:

    a_k = (1 - leak) a_{k-1} - g a_{k-d} + g n_k.

The residual variance is ``sigma^2 sum_k h_k^2`` with ``h`` the impulse response of
``g z^-d / (1 - (1-leak) z^-1 + g z^-d)`` (:func:`ristretto_grid.servo.noise_gain`). Without
leak, from the variance of the AR(1) and AR(2) processes (the closed forms the tests check it
against):

    d = 1:  g / (2 - g)                      (1 at g = 1: the residual is the last measurement)
    d = 2:  g (1 + g) / ((1 - g) (2 + g))    (0.389 at g = 0.4, 0.6 at g = 0.5)

With optical-gain compensation the modal gain is ``g / og_i`` and the loop gain ``g`` (on a
flat wavefront og = 1); in turbulence the noise is amplified by ``1 / og_i^2`` at fixed loop
gain (:func:`noise_residual_per_mode`'s ``compensation``).
"""
from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import numpy as np

from ..config import as_structured
from ..servo import noise_gain
from ..wfs.detector import Detector


# ------------------------------------------------------------------------------ loop transfer
def noise_gain_with_offload(gain: float, delay_frames: int, rate_hz: float, offload_every: int,
                            offload_gain: float, rise_time_s: float, leak: float = 0.0,
                            n_frames: int = 4000) -> float:
    """Noise gain of a mode the loop offloads to the LODM (:class:`~ristretto_grid.instrument.DMStack`):
    every ``offload_every`` frames the LODM target grows by ``offload_gain`` x the HODM modal state
    and the LODM ramps linearly to it over ``rise_time_s``; the fast loop sees HODM + LODM. A
    perfect LODM fit of the mode is assumed. The recursion is periodic in time, so the impulse
    response is averaged over the ``offload_every`` phases of the noise impulse. Same timing as
    :meth:`ristretto_grid.control.loop.Loop.run` (DM step, measurement, integrator, offload)."""
    d, g = int(delay_frames), float(gain)
    dt = 1.0 / float(rate_hz)
    tot = 0.0
    for phase in range(int(offload_every)):
        a = 0.0
        ring = [0.0] * d
        target = start = pos = 0.0
        t_since = 0.0
        acc = 0.0
        for k in range(n_frames):
            applied = ring[k % d]
            t_since += dt
            if rise_time_s == 0 or t_since >= rise_time_s:
                pos = target
            else:
                pos = start + (target - start) * t_since / rise_time_s
            r = -(applied + pos)
            acc += r * r
            n = 1.0 if k == phase else 0.0
            a = (1.0 - leak) * a + g * (r + n)
            ring[k % d] = a
            if k % offload_every == offload_every - 1:
                new = target + offload_gain * a
                if new != target:
                    start, target, t_since = pos, new, 0.0
        tot += acc
    return tot / int(offload_every)


# ------------------------------------------------------------------------------ sensor noise
def pixel_noise_variance_e2(image: np.ndarray, valid_index: np.ndarray, photons_per_frame: float,
                            excess_noise_factor: float, read_noise_e: float) -> np.ndarray:
    """Per-pixel electron variance ``F N I_j + sigma_ro^2`` of the valid pixels."""
    lam = np.maximum(np.ravel(image)[valid_index].astype(np.float64), 0.0) * float(photons_per_frame)
    return float(excess_noise_factor) * lam + float(read_noise_e) ** 2


def modal_noise_variance_m2(R: np.ndarray, image: np.ndarray, valid_index: np.ndarray,
                            photons_per_frame: float, excess_noise_factor: float = 1.0,
                            read_noise_e: float = 0.0) -> np.ndarray:
    """Per-frame measurement-noise variance of each mode [m^2 OPD RMS^2] (module docstring).

    ``R``: reconstructor (n_modes x n_signals, m per signal unit), ``image`` the noiseless frame
    at the operating point (fraction of the photons per pixel), ``valid_index`` the signal
    pixels, in signal order.
    """
    R = np.asarray(R, dtype=np.float64)
    lam = np.maximum(np.ravel(image)[valid_index].astype(np.float64), 0.0) * float(photons_per_frame)
    E = float(lam.sum())
    if E <= 0:
        raise ValueError("no light on the valid pixels")
    v = float(excess_noise_factor) * lam + float(read_noise_e) ** 2
    p = lam / E
    n_sig = lam.size
    rp = R @ p
    # sum_j (R_ij - rp_i)^2 v_j = (R^2) v - 2 rp (R v) + rp^2 sum v
    out = (R * R) @ v - 2.0 * rp * (R @ v) + rp * rp * v.sum()
    return (n_sig / E) ** 2 * out


def wfs_modal_noise_variance_m2(wfs: Any, R: np.ndarray, detector: Any,
                                opd_m: Optional[np.ndarray] = None) -> np.ndarray:
    """:func:`modal_noise_variance_m2` for a sensor object and a :class:`~ristretto_grid.wfs.detector.Detector`
    (photons per frame, F and read noise taken from it), at ``opd_m`` (None: flat)."""
    img = wfs.reference if opd_m is None else wfs.image(opd_m)
    return modal_noise_variance_m2(R, img, wfs.valid_index, detector.n_photons,
                                   detector.excess_noise_factor, detector.read_noise_e)


def modal_sensitivity2(noise_var_m2: np.ndarray, wavelength_m: float, photons_per_frame: float,
                       excess_noise_factor: float = 1.0) -> np.ndarray:
    """Sensitivity ``s_i^2`` per mode (Chambouleyron convention; 4 is the fundamental limit)
    from a photon-noise-only modal variance (read noise 0)."""
    k = 2 * np.pi / float(wavelength_m)
    return float(excess_noise_factor) / (float(photons_per_frame) * np.asarray(noise_var_m2) * k * k)


def noise_residual_per_mode(noise_var_m2: np.ndarray, gain: Any, delay_frames: int, leak: float = 0.0,
                            compensation: Any = 1.0) -> np.ndarray:
    """Closed-loop noise-only residual variance per mode [m^2]: ``sigma_i^2 c_i^2 G(g)``.

    ``gain`` the loop gain per mode (scalar or array: the *effective* loop gain, optical gain x
    modal gain), ``compensation`` the optical-gain compensation ``c_i = 1 / og_i`` applied to the
    measurement (1 on a flat wavefront).
    """
    v = np.asarray(noise_var_m2, dtype=np.float64)
    g = np.broadcast_to(np.asarray(gain, dtype=np.float64), v.shape)
    c = np.broadcast_to(np.asarray(compensation, dtype=np.float64), v.shape)
    cache = {}
    G = np.empty(v.shape)
    for i, gi in enumerate(g):
        if gi not in cache:
            cache[gi] = noise_gain(gi, delay_frames, leak)
        G[i] = cache[gi]
    return v * c * c * G


# ------------------------------------------------------------------------------ the instrument
def instrument_noise_residual(inst: Any, cfg: Any) -> dict:
    """Analytic noise-only residual per KL mode of the built instrument ``inst`` for the run
    config ``cfg`` (steady state after the B-WFS hand-over when the B-WFS is used).

    Returns a dict: ``var_m2`` (n_modes,) residual variance per mode [m^2], ``meas_rwfs_m2`` /
    ``meas_bwfs_m2`` per-frame measurement variances, ``photons_rwfs`` / ``photons_bwfs``
    photons per frame, ``noise_gain_rwfs`` / ``noise_gain_bwfs``, ``bwfs_modes`` (slice).
    With an LODM, its first ``offload_modes`` modes get :func:`noise_gain_with_offload` (perfect LODM
    fit: the fit error that leaks into the next modes is not modelled). Ignores optical-gain
    compensation (1 on a flat wavefront) and aliasing of the other modes into a sensor's
    reconstruction (``R_b`` fitted on its 100 modes only: measured negligible).
    """
    c = as_structured(cfg)
    x = c.xao
    dt = 1.0 / float(x.rate_hz)
    d = int(x.delay_frames)
    det_r = Detector.from_config(x.rwfs.detector, dt, None, enabled=False)
    meas_r = wfs_modal_noise_variance_m2(inst.rwfs.sensor, inst.rwfs.reconstructor, det_r)
    g_r = noise_gain(float(x.gain), d, float(x.leak))
    var = meas_r * g_r
    out = {"meas_rwfs_m2": meas_r, "photons_rwfs": det_r.n_photons, "noise_gain_rwfs": g_r,
           "bwfs_modes": None}
    var = var.copy()
    if bool(x.bwfs.enabled) and inst.bwfs is not None:
        lo, hi = int(x.bwfs.first_mode) - 1, int(x.bwfs.last_mode)
        det_b = Detector.from_config(x.bwfs.detector, dt, None, enabled=False)
        meas_b = wfs_modal_noise_variance_m2(inst.bwfs.sensor, inst.bwfs.reconstructor, det_b)
        g_b = noise_gain(float(x.bwfs.gain), d, float(x.leak))
        var[lo:hi] = meas_b * g_b
        out.update({"meas_bwfs_m2": meas_b, "photons_bwfs": det_b.n_photons, "noise_gain_bwfs": g_b,
                    "bwfs_modes": slice(lo, hi)})
    if inst.offload is not None and inst.offload.n_modes:
        # the offloaded modes: the HODM -> LODM offload is a second integrator (perfect LODM fit)
        n_off = int(inst.offload.n_modes)
        every = max(1, int(round(float(x.rate_hz) / float(x.offload_rate_hz))))
        rise = float(c.dm.lodm_rise_time_s)
        g_of = np.full(n_off, float(x.gain))
        src = np.array(meas_r[:n_off])
        if out["bwfs_modes"] is not None:
            lo, hi = int(x.bwfs.first_mode) - 1, int(x.bwfs.last_mode)
            sel = np.arange(n_off)
            inb = (sel >= lo) & (sel < hi)
            g_of[inb] = float(x.bwfs.gain)
            src[inb] = out["meas_bwfs_m2"][sel[inb] - lo]
        cache = {}
        for i in range(n_off):
            gi = float(g_of[i])
            if gi not in cache:
                cache[gi] = noise_gain_with_offload(gi, d, float(x.rate_hz), every, float(x.offload_gain), rise,
                                                    float(x.leak))
            var[i] = src[i] * cache[gi]
        out["offload_modes"] = n_off
    out["var_m2"] = var
    return out


def nonlinear_bias_m(wfs: Any, R: np.ndarray, modes: np.ndarray, var_m2: np.ndarray,
                     n_samples: int = 64, rng: Optional[np.random.Generator] = None,
                     rows: Optional[slice] = None) -> np.ndarray:
    """Mean modal estimate of the *noiseless* sensor on a random residual [m], per mode.

    The residual is Gaussian with independent KL coefficients of variance ``var_m2`` (the
    closed-loop noise residual of every mode); ``R`` reconstructs modes ``rows`` (default all).
    A linear sensor gives 0; the second-order response of an intensity sensor gives
    ``E[R Q(a, a)] = sum_j var_j R Q_jj``, a zero-point shift that the integrator turns into a
    static residual ``-bias`` (the loop drives the estimate, not the residual, to zero). For
    the unmodulated pyramid at 4 kHz on the flat wavefront (8.2e4 photons/frame, 28 nm RMS of
    noise residual) it is 0.26 x the noise variance on modes 4-10 (< 0.03 elsewhere).
    """
    rng = rng or np.random.default_rng(0)
    M = np.asarray(modes, dtype=np.float64)
    R = np.asarray(R, dtype=np.float64)
    sd = np.sqrt(np.asarray(var_m2, dtype=np.float64))
    rows = rows if rows is not None else slice(0, R.shape[0])
    acc = np.zeros(R.shape[0])
    for _ in range(int(n_samples)):
        a = sd * rng.standard_normal(sd.size)
        acc += R @ np.asarray(wfs.measure(M.T @ a), dtype=np.float64) - a[rows]
    return acc / int(n_samples)


def instrument_nonlinear_bias(inst: Any, cfg: Any, var_m2: np.ndarray, n_samples: int = 64,
                              seed: int = 0) -> np.ndarray:
    """:func:`nonlinear_bias_m` of the sensor that controls each mode (R-WFS, B-WFS after the
    hand-over) for the residual variances ``var_m2`` (n_modes,) [m]."""
    x = as_structured(cfg).xao
    bias = nonlinear_bias_m(inst.rwfs.sensor, inst.rwfs.reconstructor, inst.modes, var_m2, n_samples, np.random.default_rng(seed))
    if bool(x.bwfs.enabled) and inst.bwfs is not None:
        lo, hi = int(x.bwfs.first_mode) - 1, int(x.bwfs.last_mode)
        bias[lo:hi] = nonlinear_bias_m(inst.bwfs.sensor, inst.bwfs.reconstructor, inst.modes, var_m2, n_samples,
                                       np.random.default_rng(seed + 1), rows=slice(lo, hi))
    return bias


def low_order_weights(inst: Any) -> np.ndarray:
    """``||L m_i||^2`` per KL mode: the fraction of mode i's variance within 3 cycles per pupil
    (the loop's ``wfe_low_order_nm`` filter), so the low-order variance of independent modal
    residuals is ``sum_i var_i w_i``."""
    w = getattr(inst, "_noise_theory_low_order_weights", None)
    if w is None or w.size != inst.n_modes:
        lf = inst.low_order            # LowOrderFilter.rms, vectorised over the modes (its separable DFT)
        n = lf.n_px
        w = np.empty(inst.n_modes)
        for a in range(0, inst.n_modes, 100):
            p = inst.modes[a:a + 100].astype(np.float64)
            x = ((p - (p @ lf._wn)[:, None]) * lf.weights).reshape(-1, n, n)
            X = lf._dft @ (x @ lf._dft_t)
            w[a:a + 100] = np.sum(np.abs(X[:, lf._disc]) ** 2, axis=1) / (lf.m * lf.m) / lf._w2
        w.setflags(write=False)
        inst._noise_theory_low_order_weights = w     # memo on the (read-only) instrument
    return w


def photons_for_low_order_rms(inst: Any, cfg: Any, target_rms_m: float = 10e-9, sensor: str = "rwfs",
                              gain: Optional[float] = None, delay_frames: Optional[int] = None,
                              read_noise_e: Optional[float] = None,
                              excess_noise_factor: Optional[float] = None) -> float:
    """Photons per frame the sensor needs for a noise residual of ``target_rms_m`` within 3 cycles
    per pupil (SPEC section 9 anchor), the modes of that sensor (R-WFS: all; B-WFS: its modes) at
    ``gain`` / ``delay_frames`` (default: the config's loop; F and read noise default to the
    config's detector). The low-order variance is ``P / N + Q / N^2`` (photon + excess noise,
    read noise), solved exactly for ``N``."""
    x = as_structured(cfg).xao
    wfs, R, dc = (inst.rwfs.sensor, inst.rwfs.reconstructor, x.rwfs.detector) if sensor == "rwfs" else (inst.bwfs.sensor, inst.bwfs.reconstructor, x.bwfs.detector)
    F = float(dc.excess_noise_factor if excess_noise_factor is None else excess_noise_factor)
    ro = float(dc.read_noise_e if read_noise_e is None else read_noise_e)
    g = float((x.gain if sensor == "rwfs" else x.bwfs.gain) if gain is None else gain)
    d = int(x.delay_frames if delay_frames is None else delay_frames)
    G = noise_gain(g, d, float(x.leak))
    w = low_order_weights(inst)
    rows = slice(0, R.shape[0]) if sensor == "rwfs" else slice(int(x.bwfs.first_mode) - 1, int(x.bwfs.last_mode))
    img = wfs.reference
    P = float(np.sum(modal_noise_variance_m2(R, img, wfs.valid_index, 1.0, F, 0.0) * w[rows])) * G
    Q = float(np.sum(modal_noise_variance_m2(R, img, wfs.valid_index, 1.0, 0.0, ro) * w[rows])) * G if ro > 0 else 0.0
    T = float(target_rms_m) ** 2
    return (P + math.sqrt(P * P + 4.0 * T * Q)) / (2.0 * T)


def mode_bins(n_modes: int, edges: Sequence[int] = (1, 11, 31, 101, 201, 401, 701)) -> list:
    """Mode bins (0-based slices) from 1-based first-mode ``edges``, the last to ``n_modes``."""
    e = [int(v) - 1 for v in edges if int(v) - 1 < n_modes] + [int(n_modes)]
    return [slice(a, b) for a, b in zip(e[:-1], e[1:]) if b > a]
