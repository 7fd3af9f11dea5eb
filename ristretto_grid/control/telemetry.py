"""Pseudo-open-loop (POL) telemetry buffer of the adaptive control laws.

The POL of frame k is ``measurement_m(k) + applied_m(k)`` (turbulence plus measurement noise,
whatever the loop does), per mode [m OPD RMS]. :class:`PolTelemetry` keeps the latest
``window_frames`` frames of it, recorded only while the loop is *steady*: every ``gain_scale``
is 0 or 1 (no bootstrap ramp), the set of controlled modes (``gain_scale > 0``) and
``b_active`` are unchanged, for at least ``settle_frames`` frames. Any change (ramp, loss of
lock, B-WFS hand-over, a call of :meth:`restart`) empties the buffer and restarts the settling
count, so the statistics never mix two loop configurations (a different WFS on a mode changes
its noise).
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np


class PolTelemetry:
    """Ring buffer of the last ``window_frames`` POL vectors recorded in steady state."""

    def __init__(self, n_modes: int, window_frames: int, settle_frames: int = 0):
        if window_frames < 2:
            raise ValueError(f"window_frames={window_frames}: must be >= 2")
        self.n_modes = int(n_modes)
        self.window_frames = int(window_frames)
        self.settle_frames = max(0, int(settle_frames))
        self._buf = np.zeros((self.n_modes, self.window_frames))      # (modes, time): FFT-friendly
        self._mask: Optional[np.ndarray] = None
        self._b: Optional[bool] = None
        self.restart()

    def restart(self) -> None:
        """Empty the buffer and restart the settling count."""
        self._n = 0
        self._w = 0
        self._settled = 0
        self._mask = None
        self._all_on = False

    @property
    def count(self) -> int:
        """Frames recorded since the last restart (may exceed ``window_frames``)."""
        return self._n

    @property
    def full(self) -> bool:
        return self._n >= self.window_frames

    @property
    def controlled(self) -> Optional[np.ndarray]:
        """Boolean mask of the modes controlled during the recording (None before any)."""
        return self._mask

    def push(self, pol_m: np.ndarray, gain_scale: np.ndarray, b_active: bool) -> bool:
        """Record one frame; returns True when this frame restarted the buffer."""
        gs = np.asarray(gain_scale)
        if self._all_on and self._b == bool(b_active) and gs.min() == 1.0 and gs.max() == 1.0:
            on = self._mask                                   # fast path: nothing changed, all on
        else:
            steady = bool(np.all((gs == 0.0) | (gs == 1.0)))
            if not steady:
                was = self._n > 0 or self._settled > 0
                self.restart()
                return was
            on = gs > 0
        restarted = False
        if self._mask is None or self._b != bool(b_active) or (on is not self._mask and not np.array_equal(on, self._mask)):
            restarted = self._n > 0 or self._settled > 0
            self.restart()
            self._mask = on
            self._all_on = bool(on.all())
            self._b = bool(b_active)
        self._settled += 1
        if self._settled <= self.settle_frames:
            return restarted
        self._buf[:, self._w] = pol_m
        self._w = (self._w + 1) % self.window_frames
        self._n += 1
        return restarted

    def series(self, n_frames: Optional[int] = None) -> np.ndarray:
        """The latest ``n_frames`` (default: all held, at most ``window_frames``) POL vectors in
        time order, shape (n, n_modes) (a copy; the transposed view of a C-contiguous
        (n_modes, n) array, so ``series().T`` is contiguous along time)."""
        held = min(self._n, self.window_frames)
        n = held if n_frames is None else min(int(n_frames), held)
        start = (self._w - n) % self.window_frames
        if start + n <= self.window_frames:
            out = self._buf[:, start:start + n].copy()
        else:
            out = np.concatenate([self._buf[:, start:], self._buf[:, :start + n - self.window_frames]], axis=1)
        return out.T


class LodmModalShape:
    """The LODM's shape in the controlled KL modes [m OPD RMS], for the POL of the optimized gains.

    The LODM holds the offloaded part of the low-order correction (control/loop.py), so the
    turbulence of a mode is ``residual + HODM command + LODM shape``: without the LODM term the
    POL of the offloaded modes is the turbulence *minus* the LODM's (slow, stepwise) correction,
    which the gain optimiser reads as a disturbance with little low-frequency power (measured at
    quick, p50, 4 kHz: median optimized gain 0.15 on modes 1-10 with the LODM against 0.44
    without it, tests/test_control_e2e.py). The loop passes it to controllers whose
    ``pol_includes_lodm`` is true (the optimized integrator; not the predictor, see
    :class:`~.predictor.PredictiveController`).

    ``M = 2 W IF`` (n_modes, n_lodm): the pupil-weighted projection of the LODM's OPD (2 x the
    surface) per unit actuator position, built once per run (one sparse x dense product).
    :meth:`now_m` is the shape during the current frame (after the DM stack has advanced the
    LODM over it); :meth:`future_m` the shape ``frames`` frames later from the LODM's linear
    rise towards its current target (an offload decided after this frame is not known yet).
    """

    def __init__(self, lodm: Any, weighted_modes: np.ndarray, frame_s: float):
        self.lodm = lodm
        self.frame_s = float(frame_s)
        # (IF^T W^T)^T: the sparse factor on the left, dense (n_lodm, n_modes) result
        self.matrix = np.ascontiguousarray((2.0 * (lodm.influence.T @ weighted_modes.T)).T, dtype=np.float64)
        self._pos = np.empty(lodm.n_act)

    def now_m(self) -> np.ndarray:
        return self.matrix @ self.lodm.position_m

    def future_m(self, frames: int) -> Optional[np.ndarray]:
        """Shape ``frames`` frames ahead; None when the LODM is at rest (the same as now)."""
        if self.lodm.at_rest:
            return None
        return self.matrix @ self.lodm.position_after_m(frames * self.frame_s, out=self._pos)
