"""Modal controllers of the loop: one interface, the integrator of SPEC section 4.

A controller turns the modal measurement of each frame into the modal command the DMs apply
``delay_frames`` frames later (a measurement of frame k acts from frame k + d). The loop
(control/loop.py) calls, in every frame k::

    applied = controller.applied_m()     # command acting during frame k (computed at k - d)
    ...                                  # the sensors measure the residual of frame k
    controller.step(measurement_m, gain_scale, b_active, compensation)

and, on a loss of lock, ``controller.reset()`` (flat command, empty delay line). The LODM
offload reads ``controller.state_m()``.

Arguments of :meth:`Controller.step`, all ``(n_modes,)`` arrays:

- ``measurement_m``: the reconstructors' output of this frame [m OPD RMS] (R-WFS on its modes,
  the B-WFS on modes ``b_modes`` when it is active), in calibration units: an unmodulated
  pyramid with optical gain ``og`` reports ``og x`` the residual;
- ``gain_scale``: the sequencer's multiplier of the loop gain of each mode in this frame (the
  bootstrap ramp; 0 for a mode that is not controlled in this frame; 1 on the B-WFS modes);
- ``compensation``: the optical-gain compensation ``1 / og`` per mode (None: 1), so
  ``compensation * measurement_m`` is the residual estimate and
  ``compensation * measurement_m + applied_m()`` the pseudo-open-loop (POL) signal of the frame.

``gains`` (n_modes,) are the base loop gains of the R-WFS modes and ``gains_b`` those of the
B-WFS modes (``b_modes``), used where ``b_active``; controllers that tune them (optimized
modal gains) or predict (a predictive controller) implement the same interface. The law of a
run config is built by :func:`ristretto_grid.control.laws.make_law`.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Optional

import numpy as np


class Controller(ABC):
    """Interface of a modal controller with a ``delay_frames`` delay line (module docstring)."""

    def __init__(self, n_modes: int, delay_frames: int, gains: np.ndarray, gains_b: Optional[np.ndarray] = None,
                 b_modes: Any = None):
        if delay_frames < 1:
            raise ValueError(f"delay_frames={delay_frames}: must be >= 1")
        self.n_modes = int(n_modes)
        self.delay_frames = int(delay_frames)
        g = np.asarray(gains, dtype=np.float64)
        self.gains = (np.full(self.n_modes, float(g)) if g.ndim == 0 else g.copy())
        if self.gains.shape != (self.n_modes,):
            raise ValueError(f"gains of shape {self.gains.shape} for {self.n_modes} modes")
        if isinstance(b_modes, tuple):                 # (b_lo, b_hi), empty: no B-WFS
            b_modes = slice(int(b_modes[0]), int(b_modes[1])) if b_modes[1] > b_modes[0] else None
        self.b_modes = b_modes
        self.b_lo, self.b_hi = (b_modes.start, b_modes.stop) if b_modes is not None else (0, 0)
        if b_modes is None:                            # no B-WFS: an empty gains_b
            self.gains_b = np.zeros(0)
        else:
            if gains_b is None:
                raise ValueError("B-WFS modes need their gains_b")
            gb = np.asarray(gains_b, dtype=np.float64)
            self.gains_b = np.full(self.b_hi - self.b_lo, float(gb)) if gb.ndim == 0 else gb.copy()
            if self.gains_b.shape != (self.b_hi - self.b_lo,):
                raise ValueError(f"gains_b of shape {self.gains_b.shape} for modes {b_modes}")
        self._ring = np.zeros((self.delay_frames, self.n_modes))   # commands waiting to be applied
        self._k = 0                                                  # frames stepped
        #: weighted fusion (control/fusion.py): the R-WFS weight per B-WFS mode, whose gain is then
        #: w gains + (1 - w) gains_b; None: gains_b
        self.fusion_w_r: Optional[np.ndarray] = None

    def applied_m(self) -> np.ndarray:
        """The modal command [m OPD RMS] acting during the current frame (read-only view)."""
        return self._ring[self._k % self.delay_frames]

    def effective_gains(self, gain_scale: np.ndarray, b_active: bool,
                        compensation: Optional[np.ndarray]) -> np.ndarray:
        """Per-mode gain of this frame: ``((gains or gains_b) * gain_scale) * compensation``."""
        g = self.gains * gain_scale
        if b_active and self.b_modes is not None:
            b = self.b_modes
            if self.fusion_w_r is None:
                g[b] = self.gains_b * gain_scale[b]
            else:
                w = self.fusion_w_r
                g[b] = (w * self.gains[b] + (1.0 - w) * self.gains_b) * gain_scale[b]
        if compensation is not None:
            g *= compensation
        return g

    def _push(self, command_m: np.ndarray) -> None:
        """Enter this frame's command into the delay line (it acts ``delay_frames`` later)."""
        self._ring[self._k % self.delay_frames] = command_m
        self._k += 1

    @abstractmethod
    def state_m(self) -> np.ndarray:
        """The latest command state [m OPD RMS] (what the LODM offload reads and moves)."""

    @abstractmethod
    def step(self, measurement_m: np.ndarray, gain_scale: np.ndarray, b_active: bool,
             compensation: Optional[np.ndarray] = None) -> None:
        """One frame (module docstring)."""

    @abstractmethod
    def reset(self) -> None:
        """Flat command and empty delay line (a clean re-acquisition)."""


class ModalIntegrator(Controller):
    """The modal integrator of SPEC section 4: ``a <- (1 - leak) a + g * measurement``.

    ``g`` is :meth:`Controller.effective_gains` (loop gain x sequencer ramp x optical-gain
    compensation per mode); ``a`` enters the delay line every frame.
    """

    def __init__(self, n_modes: int, delay_frames: int, gains: np.ndarray, gains_b: Optional[np.ndarray] = None,
                 b_modes: Optional[slice] = None, leak: float = 0.0):
        super().__init__(n_modes, delay_frames, gains, gains_b, b_modes)
        if not 0.0 <= leak < 1.0:
            raise ValueError(f"leak={leak}: must be in [0, 1)")
        self.leak = float(leak)
        self._a = np.zeros(self.n_modes)

    def state_m(self) -> np.ndarray:
        return self._a

    def step(self, measurement_m: np.ndarray, gain_scale: np.ndarray, b_active: bool,
             compensation: Optional[np.ndarray] = None) -> None:
        delta = self.effective_gains(gain_scale, b_active, compensation) * measurement_m
        if self.leak:
            self._a *= (1 - self.leak)
        self._a += delta
        self._push(self._a)

    def reset(self) -> None:
        self._a[:] = 0.0
        self._ring[:] = 0.0


class ModalIIR(Controller):
    """A per-mode IIR law (servo.py, "IIR laws"): ``a_k = sum_i alpha_i a_{k-i} + y_k``,
    ``y_k = sum_j beta_j x_{k-j}``, ``x_k = g m_k`` (``g``: :meth:`Controller.effective_gains`).

    ``alpha`` (n_modes, n_a) are ``-A[1:]`` and ``beta`` (n_modes, n_b) ``B[1:]`` of each
    mode's filter (zero-padded to the longest; ``A[0] = B[0] = 1``). One pole at 1 and no zero
    is the integrator, with the same floating-point operations in the same order as
    :class:`ModalIntegrator` (``1.0 * a + x``), hence the same records; one pole at ``1 - leak``
    is its leaky form (``ModalIntegrator``'s ``(1 - leak) a + x``).
    """

    def __init__(self, n_modes: int, delay_frames: int, gains: np.ndarray, gains_b: Optional[np.ndarray],
                 b_modes: Any, alpha: np.ndarray, beta: np.ndarray):
        super().__init__(n_modes, delay_frames, gains, gains_b, b_modes)
        self.alpha = np.asarray(alpha, dtype=np.float64).reshape(self.n_modes, -1)
        self.beta = np.asarray(beta, dtype=np.float64).reshape(self.n_modes, -1)
        self._a = np.zeros((max(self.alpha.shape[1], 1), self.n_modes))   # a_{k-1}, a_{k-2}, ...
        self._x = np.zeros((self.beta.shape[1], self.n_modes))            # x_{k-1}, x_{k-2}, ...
        self._alpha_t = [np.ascontiguousarray(self.alpha[:, i]) for i in range(self.alpha.shape[1])]
        self._beta_t = [np.ascontiguousarray(self.beta[:, j]) for j in range(self.beta.shape[1])]

    @classmethod
    def from_bins(cls, n_modes: int, delay_frames: int, gains: np.ndarray, gains_b: Optional[np.ndarray],
                  b_modes: Any, bins: Any, poles: Any, zeros: Any) -> "ModalIIR":
        """Filters per mode bin: ``bins`` the 0-based first mode of each bin (increasing from
        0), ``poles`` / ``zeros`` one list per bin."""
        from ..servo import iir_coefficients   # leaf module

        coeffs = [iir_coefficients(p, z) for p, z in zip(poles, zeros)]
        na = max(a.size - 1 for a, _ in coeffs)
        nb = max(b.size - 1 for _, b in coeffs)
        alpha, beta = np.zeros((int(n_modes), na)), np.zeros((int(n_modes), nb))
        which = np.searchsorted(np.asarray(bins), np.arange(int(n_modes)), side="right") - 1
        for i, (A, B) in enumerate(coeffs):
            sel = which == i
            alpha[sel, :A.size - 1] = -A[1:]
            beta[sel, :B.size - 1] = B[1:]
        return cls(n_modes, delay_frames, gains, gains_b, b_modes, alpha, beta)

    def state_m(self) -> np.ndarray:
        return self._a[0]

    def step(self, measurement_m: np.ndarray, gain_scale: np.ndarray, b_active: bool,
             compensation: Optional[np.ndarray] = None) -> None:
        x = self.effective_gains(gain_scale, b_active, compensation) * measurement_m
        y = x
        for j, b in enumerate(self._beta_t):
            y = y + b * self._x[j]
        a = y if not self._alpha_t else self._alpha_t[0] * self._a[0] + y
        for i in range(1, len(self._alpha_t)):
            a += self._alpha_t[i] * self._a[i]
        if self._x.shape[0]:
            self._x[1:] = self._x[:-1].copy()
            self._x[0] = x
        if self._a.shape[0] > 1:
            self._a[1:] = self._a[:-1].copy()
        self._a[0] = a
        self._push(self._a[0])

    def reset(self) -> None:
        self._a[:] = 0.0
        self._x[:] = 0.0
        self._ring[:] = 0.0
