"""Optical-gain estimation and compensation of the (unmodulated) pyramid and Zernike WFS.

Method: modal probes on the actual closed-loop residual. Around the current residual
wavefront phi_res, the sensor's response to a small push-pull of mode i, projected back on
mode i through the calibration reconstructor, is the optical gain of that mode:

    og_i = [R (s(phi_res + a m_i) - s(phi_res - a m_i)) / (2 a)]_i

(og_i = 1 on a flat wavefront, by construction of R). It is measured on a subset of modes
spread in log(index), interpolated in log(index) to every mode, and averaged over several
residual instants (an exponential running mean). The modal gains are divided by og_i.

Why probes and not the convolutional model: the probes use the same optics as the loop
(3-sided pyramid, spiders, pixel binning, the Zernike dot), so no model approximation enters,
and the cost is bounded (2 x n_probe sensor evaluations per update, a few updates per run);
the convolutional model needs the mask impulse response for each sensor and is exact only for
small residuals. ``xao.optical_gain=none`` disables the compensation.
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np


def probe_modes(n_modes: int, n_probe: int = 16, first: int = 0) -> np.ndarray:
    """Indices (0-based) of probe modes spread in log(index) over [first, n_modes)."""
    n_probe = min(n_probe, n_modes - first)
    idx = np.unique(np.round(np.geomspace(first + 1, n_modes, n_probe)).astype(int) - 1)
    return idx


def measure_optical_gains(wfs: Any, R: np.ndarray, modes: np.ndarray, residual_opd_m: np.ndarray,
                          probe_idx: np.ndarray, amplitude_m: float,
                          mode_offset: int = 0) -> np.ndarray:
    """Optical gains of modes ``probe_idx`` around ``residual_opd_m`` (noiseless sensor).

    ``R`` rows are modes ``mode_offset .. mode_offset + R.shape[0]``; ``probe_idx`` index the
    full basis ``modes``.
    """
    og = np.empty(len(probe_idx))
    opd = np.empty_like(residual_opd_m)
    for j, i in enumerate(probe_idx):
        np.add(residual_opd_m, amplitude_m * modes[i], out=opd)
        sp = wfs.measure(opd)
        np.subtract(residual_opd_m, amplitude_m * modes[i], out=opd)
        sm = wfs.measure(opd)
        row = R[i - mode_offset]
        og[j] = float(row @ (sp - sm)) / (2 * amplitude_m)
    return og


def interpolate_gains(probe_idx: np.ndarray, og: np.ndarray, n_modes: int,
                      floor: float = 0.05) -> np.ndarray:
    """Optical gains of all modes from the probed ones (linear in log(index))."""
    x = np.log(probe_idx + 1.0)
    xi = np.log(np.arange(n_modes) + 1.0)
    return np.clip(np.interp(xi, x, og), floor, 2.0)


class OpticalGainTracker:
    """Running estimate of the per-mode optical gains of one WFS.

    ``update(residual_opd_m)`` probes the sensor around the residual and folds the result into
    an exponential running mean (weight ``memory`` for the past); ``compensation`` is 1/og.
    """

    def __init__(self, wfs: Any, R: np.ndarray, modes: np.ndarray, amplitude_m: float,
                 n_modes: int, mode_offset: int = 0, n_probe: int = 16, memory: float = 0.5):
        self.wfs = wfs
        self.R = R
        self.modes = modes
        self.amplitude_m = amplitude_m
        self.n_modes = n_modes
        self.mode_offset = mode_offset
        self.probe_idx = probe_modes(mode_offset + n_modes, n_probe, first=mode_offset)
        self.memory = memory
        self.og: Optional[np.ndarray] = None
        self.n_updates = 0

    def update(self, residual_opd_m: np.ndarray) -> np.ndarray:
        og_p = measure_optical_gains(self.wfs, self.R, self.modes, residual_opd_m, self.probe_idx,
                                     self.amplitude_m, self.mode_offset)
        og = interpolate_gains(self.probe_idx - self.mode_offset, og_p, self.n_modes)
        self.og = og if self.og is None else self.memory * self.og + (1 - self.memory) * og
        self.n_updates += 1
        return self.og

    @property
    def compensation(self) -> np.ndarray:
        if self.og is None:
            return np.ones(self.n_modes)
        return 1.0 / self.og
