"""Per-mode fusion of the R-WFS and B-WFS estimates on the modes both measure (``xao.fusion``).

``split`` (the default): after the hand-over the B-WFS alone measures its modes
(``xao.bwfs.first_mode..last_mode``), the R-WFS the others. ``weighted``: on the B-WFS modes
each sensor's optical-gain-compensated estimate ``c_S m_S`` (``c_S = 1 / og_S``) is combined with
inverse-variance weights,

    a_hat = w_R c_R m_R + (1 - w_R) c_B m_B,   w_R = v_B / (v_R + v_B),   v_S = c_S^2 sigma_S^2,

``sigma_S^2`` the per-frame measurement-noise variance of sensor S in the mode, in calibration
units, from the noise model (control/noise_theory.py: photon, excess and read noise at the
operating point). For independent unbiased estimates its variance ``v_R v_B / (v_R + v_B)`` is
at most ``min(v_R, v_B)``: adding a sensor never makes a mode's estimate noisier.

A sensor with a known bias in a mode is excluded there (weight 0, the other sensor alone):
the listed modes of ``xao.fusion_exclude_rwfs`` / ``xao.fusion_exclude_bwfs`` (1-based index
sets, e.g. the unmodulated pyramid's cross-talk on petal modes appended after the KL modes),
and every mode whose optical gain is below the sensor's hand-over gate
(``xao.rwfs_min_optical_gain``, ``xao.bwfs.min_optical_gain``; 0: no gate): out of its linear
range. Both excluded: the B-WFS (today's split).

With optimized gains (``xao.gain_mode=optimized``) the variances come from the loop's telemetry
once it has a window: every ``xao.gain_update_s`` the white-noise plateau (top 30 % below
Nyquist, control/modal_gains.py ``pol_statistics``) of each sensor's own compensated
pseudo-open-loop series ``c_S m_S + applied`` over the last ``xao.gain_window_s`` of steady
loop; that plateau holds every high-frequency measurement error of the sensor (detector noise,
aliasing), not only the noise model's.

Loop gain of a fused mode (fixed gains): ``w_R g_R + (1 - w_R) g_B``, so a mode the B-WFS
dominates keeps the B-WFS gain and one the R-WFS dominates the R-WFS gain
(:attr:`~.controllers.Controller.fusion_w_r`). With optimized gains the fused modes run at
``gains_b``, optimized on the fused telemetry.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numpy as np


def inverse_variance_weights(var_r: np.ndarray, var_b: np.ndarray, exclude_r: Optional[np.ndarray] = None,
                             exclude_b: Optional[np.ndarray] = None) -> np.ndarray:
    """``w_R = v_B / (v_R + v_B)`` per mode (0.5 where both are 0), 0 where the R-WFS is
    excluded, 1 where only the B-WFS is excluded."""
    vr, vb = np.asarray(var_r, dtype=np.float64), np.asarray(var_b, dtype=np.float64)
    tot = vr + vb
    with np.errstate(invalid="ignore", divide="ignore"):
        w = np.where(tot > 0, vb / np.where(tot > 0, tot, 1.0), 0.5)
    if exclude_b is not None:
        w = np.where(exclude_b, 1.0, w)
    if exclude_r is not None:
        w = np.where(exclude_r, 0.0, w)
    return w


def fused_variance(var_r: np.ndarray, var_b: np.ndarray, w_r: np.ndarray) -> np.ndarray:
    """Variance of ``w_R a_R + (1 - w_R) a_B`` for independent estimates of variances ``var_r``, ``var_b``."""
    return w_r * w_r * np.asarray(var_r) + (1 - w_r) ** 2 * np.asarray(var_b)


def index_mask(modes_1based: Sequence[int], first: int, end: int) -> np.ndarray:
    """Boolean mask over the 0-based modes ``first..end - 1`` of the 1-based ``modes_1based``."""
    m = np.zeros(end - first, dtype=bool)
    idx = np.asarray([int(v) - 1 for v in modes_1based], dtype=int)
    idx = idx[(idx >= first) & (idx < end)]
    m[idx - first] = True
    return m


@dataclass
class Fusion:
    """The weighted fusion of a run on the B-WFS modes ``modes`` (module docstring).

    ``var_r_m2`` / ``var_b_m2``: per-frame noise variances of the two sensors' raw estimates on
    those modes [m^2]; ``exclude_r`` / ``exclude_b``: the fixed exclusion masks; ``gate_r`` /
    ``gate_b``: the optical-gain floors below which a sensor is excluded in a mode (0: none).
    """

    modes: slice
    var_r_m2: np.ndarray
    var_b_m2: np.ndarray
    exclude_r: np.ndarray
    exclude_b: np.ndarray
    gate_r: float = 0.0
    gate_b: float = 0.0
    telemetry: Optional["FusionTelemetry"] = None
    #: variances of the compensated estimates measured from the telemetry (None: the noise model)
    measured: Optional[tuple] = None

    def observe(self, m_r: np.ndarray, comp_r: Any, m_b: np.ndarray, comp_b: Any, applied_m: np.ndarray) -> None:
        """Record the frame's POL of both sensors on the fused modes (with telemetry); on an
        update frame replace the variances by the measured ones."""
        if self.telemetry is not None:
            v = self.telemetry.push(comp_r * m_r + applied_m, comp_b * m_b + applied_m)
            if v is not None:
                self.measured = v

    def weights(self, comp_r: Any, comp_b: Any) -> np.ndarray:
        """``w_R`` per B-WFS mode for the compensations ``comp_r`` / ``comp_b`` (1 / og; arrays on
        these modes or scalars)."""
        cr = np.broadcast_to(np.asarray(comp_r, dtype=np.float64), self.var_r_m2.shape)
        cb = np.broadcast_to(np.asarray(comp_b, dtype=np.float64), self.var_b_m2.shape)
        ex_r, ex_b = self.exclude_r, self.exclude_b
        if self.gate_r > 0:
            ex_r = ex_r | (1.0 / cr < self.gate_r)
        if self.gate_b > 0:
            ex_b = ex_b | (1.0 / cb < self.gate_b)
        if self.measured is not None:
            return inverse_variance_weights(self.measured[0], self.measured[1], ex_r, ex_b)
        return inverse_variance_weights(cr * cr * self.var_r_m2, cb * cb * self.var_b_m2, ex_r, ex_b)

    def combine(self, m_r: np.ndarray, comp_r: Any, m_b: np.ndarray, comp_b: Any, out: np.ndarray) -> np.ndarray:
        """Write the fused residual estimate of the B-WFS modes into ``out`` (their slice of the
        measurement) and return ``w_R``."""
        w = self.weights(comp_r, comp_b)
        np.multiply(w * comp_r, m_r, out=out)
        out += (1.0 - w) * comp_b * m_b
        return w

    @classmethod
    def from_config(cls, cfg: Any, inst: Any, detectors: Any) -> Optional["Fusion"]:
        """The fusion of ``cfg.xao`` on the instrument ``inst`` (None: ``split`` or no B-WFS).
        Noise variances from the noise model with the run's detectors (0 for a detector
        without noise)."""
        from .noise_theory import wfs_modal_noise_variance_m2   # local: noise_theory imports the detector

        x = cfg.xao
        if str(x.fusion) != "weighted" or inst.bwfs is None or not bool(x.bwfs.enabled):
            return None
        b = inst.bwfs.modes

        def var(ch: Any, det: Any, rows: slice) -> np.ndarray:
            if det is None or not det.enabled:
                return np.zeros(b.stop - b.start)
            v = wfs_modal_noise_variance_m2(ch.sensor, ch.reconstructor, det)
            return np.asarray(v[rows], dtype=np.float64)

        tel = None
        if str(x.gain_mode) == "optimized":
            rate = float(x.rate_hz)
            tel = FusionTelemetry(b.stop - b.start, rate, max(32, int(round(float(x.gain_window_s) * rate))),
                                  max(1, int(round(float(x.gain_update_s) * rate))),
                                  int(round(float(x.control_settle_s) * rate)))
        return cls(modes=b, var_r_m2=var(inst.rwfs, detectors.rwfs, b), telemetry=tel,
                   var_b_m2=var(inst.bwfs, detectors.bwfs, slice(0, b.stop - b.start)),
                   exclude_r=index_mask(x.fusion_exclude_rwfs, b.start, b.stop),
                   exclude_b=index_mask(x.fusion_exclude_bwfs, b.start, b.stop),
                   gate_r=float(x.rwfs_min_optical_gain), gate_b=float(x.bwfs.min_optical_gain))


class FusionTelemetry:
    """The two sensors' compensated POL on the fused modes over a sliding window, and their
    white-noise variances every ``update_frames`` once the window is full (module docstring)."""

    def __init__(self, n_modes: int, rate_hz: float, window_frames: int, update_frames: int, settle_frames: int = 0):
        from .telemetry import PolTelemetry

        self.rate_hz = float(rate_hz)
        self.update_frames = int(update_frames)
        self.r = PolTelemetry(n_modes, window_frames, settle_frames)
        self.b = PolTelemetry(n_modes, window_frames, settle_frames)
        self._ones = np.ones(n_modes)
        self._since = 0

    def push(self, pol_r: np.ndarray, pol_b: np.ndarray) -> Optional[tuple]:
        """Record one frame; ``(var_r, var_b)`` per mode [m^2] on an update frame, else None."""
        from .modal_gains import pol_statistics

        self.r.push(pol_r, self._ones, True)
        self.b.push(pol_b, self._ones, True)
        self._since += 1
        if self._since < self.update_frames or not (self.r.full and self.b.full):
            return None
        self._since = 0
        return (pol_statistics(self.r.series(), self.rate_hz)[2], pol_statistics(self.b.series(), self.rate_hz)[2])
