"""Controller interface of the frame loop (issue 11) -- MINIMAL LOCAL STAND-IN.

This file exists only so that the control laws of issue 12 (:mod:`.modal_gains`,
:mod:`.predictor`) can be built and tested before the loop split; the integrator of issue 11
replaces it with the real ``controllers.py`` (same names and signatures).

Conventions (the loop's): one call of :meth:`Controller.step` per loop frame. The modal
command written by the step of frame k acts during frame ``k + delay_frames`` (a measurement of
frame k acts from frame k + d; ``applied_m()`` of frame k is the state written at frame k - d).
The pseudo-open-loop (POL) signal of frame k is ``measurement_m(k) + applied_m(k)``. All modal
quantities are in metres of OPD RMS over the pupil.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Tuple

import numpy as np


class Controller(ABC):
    """Modal controller with a pure delay line of ``delay_frames`` frames.

    Attributes: ``n_modes``, ``delay_frames``, ``gains`` (n_modes,) the base loop gains per mode,
    ``gains_b`` (b_hi - b_lo,) the B-WFS loop gains used on modes ``b_lo:b_hi`` when the
    B-WFS is active.
    """

    n_modes: int
    delay_frames: int
    gains: np.ndarray
    gains_b: np.ndarray

    def __init__(self, n_modes: int, delay_frames: int, gains: Any, gains_b: Any,
                 b_range: Tuple[int, int] = (0, 0), leak: float = 0.0):
        if int(delay_frames) < 1:
            raise ValueError(f"delay_frames={delay_frames}: must be >= 1 frame")
        self.n_modes = int(n_modes)
        self.delay_frames = int(delay_frames)
        self.b_lo, self.b_hi = int(b_range[0]), int(b_range[1])
        if not 0 <= self.b_lo <= self.b_hi <= self.n_modes:
            raise ValueError(f"b_range={b_range}: must satisfy 0 <= b_lo <= b_hi <= n_modes={n_modes}")
        self.gains = np.broadcast_to(np.asarray(gains, dtype=float), (self.n_modes,)).copy()
        self.gains_b = np.broadcast_to(np.asarray(gains_b, dtype=float), (self.b_hi - self.b_lo,)).copy()
        self.leak = float(leak)
        self._ring = np.zeros((self.delay_frames, self.n_modes))
        self._ptr = 0

    def effective_gains(self, b_active: bool) -> np.ndarray:
        """Loop gain per mode this frame (before ``gain_scale``): ``gains``, with ``gains_b`` on
        modes ``b_lo:b_hi`` when ``b_active``."""
        if not b_active or self.b_hi == self.b_lo:
            return self.gains
        g = self.gains.copy()
        g[self.b_lo:self.b_hi] = self.gains_b
        return g

    @abstractmethod
    def reset(self) -> None:
        """Flat command, empty delay line (loss of lock)."""

    def applied_m(self) -> np.ndarray:
        """(n_modes,) modal command [m OPD RMS] acting during the current frame."""
        return self._ring[self._ptr]

    @abstractmethod
    def state_m(self) -> np.ndarray:
        """Latest command state [m OPD RMS] (the LODM offload reads it)."""

    @abstractmethod
    def step(self, measurement_m: np.ndarray, gain_scale: np.ndarray, b_active: bool) -> None:
        """One frame (see the module docstring)."""

    def _push(self, state: np.ndarray) -> None:
        self._ring[self._ptr] = state
        self._ptr = (self._ptr + 1) % self.delay_frames


class ModalIntegrator(Controller):
    """Today's law: ``a <- (1 - leak) a + g * gain_scale * measurement_m``."""

    def __init__(self, n_modes: int, delay_frames: int, gains: Any, gains_b: Any,
                 b_range: Tuple[int, int] = (0, 0), leak: float = 0.0):
        super().__init__(n_modes, delay_frames, gains, gains_b, b_range, leak)
        self._a = np.zeros(self.n_modes)

    def reset(self) -> None:
        self._a[:] = 0.0
        self._ring[:] = 0.0
        self._ptr = 0

    def state_m(self) -> np.ndarray:
        return self._a

    def step(self, measurement_m: np.ndarray, gain_scale: np.ndarray, b_active: bool) -> None:
        if self.leak:
            self._a *= (1.0 - self.leak)
        self._a += self.effective_gains(b_active) * gain_scale * measurement_m
        self._push(self._a)


def make_controller(cfg: Any, n_modes: int, b_range: Tuple[int, int]) -> Controller:
    """The controller of ``cfg.xao`` (local stand-in: dispatches to the issue-12 laws)."""
    from .laws import make_law

    return make_law(cfg, n_modes, b_range)
