"""The ideal sensor of the error-budget ablations (``ablation.ideal_sensor``).

Its measurement is the modal projection of the residual OPD at the sensor's own wavelength
row onto the modes its channel controls: what a perfectly linear sensor with optical gain 1,
no aliasing and no WFS optics would report. With ``ablation.ideal_sensor_noise`` it adds
Gaussian noise of the *real* sensor's calibrated per-mode variance: that of the channel's
reconstructor applied to the detector noise of its flat-wavefront image, measured once per run
by Monte Carlo with the run's detector model (``n_draws`` reads of the noiseless image, its own
seeded stream). So the ideal sensor keeps the photon-noise term of the budget and removes the
sensor's non-linearity and aliasing.
"""
from __future__ import annotations

import copy
from typing import Any, Optional

import numpy as np

from .reconstructor import LoopMatrix


def calibrated_noise_rms_m(channel: Any, detector: Any, rng: np.random.Generator, n_draws: int = 64) -> np.ndarray:
    """Per-mode RMS [m OPD] of the channel's modal estimate from detector noise alone.

    ``n_draws`` noisy reads of the sensor's flat-wavefront image through a copy of ``detector``
    drawing from ``rng``; the sample standard deviation of the reconstructed modes (relative
    statistical error ``1 / sqrt(2 (n_draws - 1))``, 9 % at 64 draws).
    """
    det = copy.copy(detector)
    det.rng = rng
    flat = channel.sensor.image(np.zeros(channel.sensor.pupil.n_px ** 2), windows_only=True)
    est = np.empty((n_draws, channel.n_modes))
    for i in range(n_draws):
        est[i] = channel.loop_matrix.matvec(channel.sensor.signal(det.read(flat)))
    return est.std(axis=0, ddof=1)


class IdealSensor:
    """Modal projection of the residual at ``channel.row`` on ``channel.modes`` (+ noise)."""

    def __init__(self, inst: Any, channel: Any, dtype: str, noise_rms_m: Optional[np.ndarray] = None,
                 rng: Optional[np.random.Generator] = None):
        self.channel = channel
        self._proj = LoopMatrix(inst.projection.weighted[channel.index], dtype)
        self.noise_rms_m = None if noise_rms_m is None else np.asarray(noise_rms_m, dtype=np.float32)
        if self.noise_rms_m is not None and rng is None:
            raise ValueError("an ideal sensor with noise needs a numpy.random.Generator")
        self.rng = rng

    def measure(self, residual_row_m: np.ndarray) -> np.ndarray:
        """Modal estimate [m OPD RMS] of the channel's modes from one residual OPD row."""
        m = self._proj.matvec(residual_row_m)
        if self.noise_rms_m is not None:
            m += self.noise_rms_m * self.rng.standard_normal(m.size, dtype=np.float32)
        return m
