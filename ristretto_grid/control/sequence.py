"""The acquisition sequence of a run: which sensor controls which modes in each frame.

No optics here: the :class:`AcquisitionSequencer` is a state machine on frame indices,
unit-tested on its own (``tests/test_sequence.py``). The loop asks it for the plan of every
frame (:meth:`AcquisitionSequencer.plan`) and tells it the residual after the frame
(:meth:`AcquisitionSequencer.after_frame`). The two hand-over gates are callables the loop
passes to ``plan``; the sequencer calls them only in the frame where a gate is due (they
measure optical gains on that frame's residual) and they return whether the hand-over may
happen.

The sequence (SPEC section 4 and control/loop.py's docstring for the measurements behind it):

1. **Modulated bootstrap** (an unmodulated pyramid R-WFS only, ``bootstrap_frames`` > 0,
   from ``xao.bootstrap_s``):
   frames ``[boot_start, boot_end)`` read the same pyramid modulated at
   ``xao.bootstrap_modulation_lod``; its modes' gains ramp from ``ramp_factor`` to 1 over
   the first third of the bootstrap.
2. **R-WFS hand-over** at ``boot_end``: the ``rwfs_gate`` (the unmodulated sensor's optical
   gains measured on the residual) may hold the modulated sensor for another
   ``og_update_frames``. After it, the unmodulated sensor's gains ramp from ``ramp_factor``
   to 1 over ``ramp_frames``; without a bootstrap the number of controlled modes also grows
   from ``ramp_mode_fraction`` of them to all over that ramp.
3. **B-WFS hand-over** at ``switch_frame`` (``xao.t_switch_s``), never during a
   (re-)acquisition (before ``acq_end``): the ``bwfs_gate`` may postpone it by
   ``og_update_frames`` at a time. From then on the B-WFS controls its modes (``b_active``).
4. **Loss of lock** (after a bootstrap, once the unmodulated ramp is over, at most
   ``max_relocks`` times): a residual above ``relock_rad`` for ``relock_frames`` frames
   starts a clean re-acquisition from the next frame: the controller restarts flat
   (:attr:`FrameEvent.RELOCK`), a new modulated bootstrap runs (the ``max_relocks``-th one
   lasts to the end of the run), the B-WFS gives its modes back until the re-acquisition
   ends and then passes its gate again, and the divergence check pauses for
   ``settle_frames``.
5. **Divergence**: from ``grace_frames`` on (moved by re-acquisitions), a residual above
   ``divergence_rad`` for ``divergence_frames`` frames, or a non-finite one, ends the run
   (:attr:`FrameEvent.DIVERGED`, with :attr:`AcquisitionSequencer.reason`).

Periodic optical-gain updates (``update_optical_gains``) fall every ``og_update_frames``
from ``grace_frames`` on; long-exposure averages run from ``conv_frame`` on (``averaging``).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Callable, Optional

from ..config import XaoConfig

Gate = Optional[Callable[[], bool]]


@dataclass(frozen=True)
class SequenceTiming:
    """Every time of the sequence, in frames (see the module docstring)."""

    n_frames: int
    n_modes: int                   # controlled modes (the no-bootstrap mode ramp)
    bootstrap_frames: int          # 0: no modulated bootstrap
    ramp_frames: int
    ramp_factor: float
    ramp_mode_fraction: float
    switch_frame: int              # > n_frames: no B-WFS
    og_update_frames: int
    grace_frames: int
    settle_frames: int             # divergence pause after a re-acquisition starts
    divergence_rad: float
    divergence_frames: int
    relock_rad: float
    relock_frames: int
    max_relocks: int
    conv_frame: int
    conv_s: float                  # start of the averaging window [s]
    rate_hz: float

    @classmethod
    def from_config(cls, xao: XaoConfig, duration_s: float, n_modes: int, bootstrap: bool,
                    bwfs: bool) -> "SequenceTiming":
        """Timing of the ``xao`` block; ``bootstrap``/``bwfs``: the instrument has those sensors."""
        x = xao
        rate = float(x.rate_hz)
        n_frames = max(1, int(round(duration_s * rate)))
        use_b = bool(x.bwfs.enabled) and bwfs
        boot = int(round(x.bootstrap_s * rate)) if bootstrap else 0
        frames = lambda s: max(1, int(round(s * rate)))  # noqa: E731
        settle = int(round(0.02 * rate))
        conv_s = averaging_start_s(x, duration_s)
        return cls(n_frames=n_frames, n_modes=int(n_modes), bootstrap_frames=boot,
                   ramp_frames=max(1, int(x.gain_ramp_frames)), ramp_factor=float(x.gain_ramp_start),
                   ramp_mode_fraction=float(x.gain_ramp_mode_fraction),
                   switch_frame=int(round(x.t_switch_s * rate)) if use_b else n_frames + 1,
                   og_update_frames=frames(x.optical_gain_update_s), grace_frames=boot + settle,
                   settle_frames=settle, divergence_rad=float(x.divergence_rad_1600),
                   divergence_frames=frames(x.divergence_time_s), relock_rad=float(x.relock_rad_1600),
                   relock_frames=frames(x.relock_time_s), max_relocks=int(x.max_relocks),
                   conv_frame=int(round(conv_s * rate)), conv_s=conv_s, rate_hz=rate)


def averaging_start_s(xao: XaoConfig, duration_s: float) -> float:
    """Start of the averaging window of the long-exposure quantities [s] (``xao`` block): t_switch
    + 20 ms when the B-WFS is used (20 ms + the gain ramp otherwise), capped at half the run duration."""
    x = xao
    ramp_s = x.gain_ramp_frames / x.rate_hz
    t = (x.t_switch_s + 0.02) if (x.bwfs.enabled and x.t_switch_s < duration_s) else (0.02 + ramp_s)
    return min(t, 0.5 * duration_s)


@dataclass(frozen=True)
class FramePlan:
    """What the loop does in one frame."""

    k: int
    modulated: bool                # the R-WFS reads the modulated bootstrap sensor
    b_active: bool                 # the B-WFS controls its modes
    ramp: float                    # loop-gain multiplier of the R-WFS modes
    n_ramp_modes: Optional[int]    # only the first n modes are controlled (None: all)
    skip_bwfs_rows: bool           # the R-WFS reconstructor may skip the B-WFS modes' rows
    update_optical_gains: bool     # periodic optical-gain update after this frame's command
    averaging: bool                # the frame enters the long-exposure averages


class FrameEvent(enum.Enum):
    CONTINUE = "continue"
    RELOCK = "relock"              # loss of lock: restart the controller flat from the next frame
    DIVERGED = "diverged"          # stop the run (reason in AcquisitionSequencer.reason)


class AcquisitionSequencer:
    """State machine of the acquisition sequence (module docstring)."""

    def __init__(self, timing: SequenceTiming):
        self.timing = tm = timing
        self.boot_start = 0
        self.boot_end = tm.bootstrap_frames      # modulated R-WFS for boot_start <= k < boot_end
        self.acq_end = tm.bootstrap_frames       # end of the (re-)acquisition: no B-WFS before it
        self.switch_frame = tm.switch_frame
        self.div_from = tm.grace_frames
        self.b_on = False                        # the B-WFS controls its modes
        self.bwfs_switch_frame: Optional[int] = None   # first frame with the B-WFS on
        self.n_relocks = 0
        self.n_modulated = 0
        self._lost = 0
        self._above = 0
        self.reason = ""

    def plan(self, k: int, rwfs_gate: Gate = None, bwfs_gate: Gate = None) -> FramePlan:
        """The plan of frame ``k``. ``rwfs_gate``/``bwfs_gate``: called when that hand-over is
        due in this frame (None: no optical gains are measured, the hand-over happens on time)."""
        tm = self.timing
        if k == self.switch_frame and not self.b_on and bwfs_gate is not None:
            if k < self.acq_end:                 # no hand-over while (re-)acquiring
                self.switch_frame = self.acq_end
            elif not bwfs_gate():
                self.switch_frame += tm.og_update_frames
        b_active = k >= self.switch_frame and k >= self.acq_end
        if k == self.boot_end and rwfs_gate is not None and tm.bootstrap_frames:
            if not rwfs_gate():                  # stay modulated a while longer
                self.boot_end += tm.og_update_frames
        modulated = k < self.boot_end
        n_ramp_modes = None
        if modulated:
            self.n_modulated += 1
            f = min(1.0, (k - self.boot_start) / max(1, tm.bootstrap_frames // 3))
            ramp = tm.ramp_factor + (1 - tm.ramp_factor) * f
        else:
            kk = k - self.boot_end
            f = min(1.0, kk / tm.ramp_frames)
            ramp = tm.ramp_factor + (1 - tm.ramp_factor) * f
            if kk < tm.ramp_frames and not tm.bootstrap_frames:
                n_ramp_modes = max(1, int(tm.n_modes * (tm.ramp_mode_fraction + (1 - tm.ramp_mode_fraction) * f)))
        if b_active:
            self.b_on = True
            if self.bwfs_switch_frame is None:
                self.bwfs_switch_frame = k
        update = k >= tm.grace_frames and (k - tm.grace_frames) % tm.og_update_frames == 0
        return FramePlan(k=k, modulated=modulated, b_active=b_active, ramp=ramp, n_ramp_modes=n_ramp_modes,
                         skip_bwfs_rows=b_active, update_optical_gains=update, averaging=self.averaging(k))

    def averaging(self, k: int) -> bool:
        """Whether frame ``k`` enters the long-exposure averages (known before its plan)."""
        return k >= self.timing.conv_frame

    def after_frame(self, k: int, residual_rad: float) -> FrameEvent:
        """Tell the residual RMS phase [rad at 1600 nm] of frame ``k``; returns what follows."""
        tm = self.timing
        t = k * (1.0 / tm.rate_hz)
        if not math.isfinite(residual_rad):
            self.reason = f"non-finite residual at t={t:.4f} s"
            return FrameEvent.DIVERGED
        event = FrameEvent.CONTINUE
        if tm.bootstrap_frames and k >= self.boot_end + tm.ramp_frames and self.n_relocks < tm.max_relocks:
            self._lost = self._lost + 1 if residual_rad > tm.relock_rad else 0
            if self._lost >= tm.relock_frames:   # loss of lock: clean re-acquisition, modulated
                self.n_relocks += 1
                self.boot_start, self.acq_end = k + 1, k + 1 + tm.bootstrap_frames
                # the last allowed re-acquisition stays on the modulated sensor to the end
                self.boot_end = self.acq_end if self.n_relocks < tm.max_relocks else tm.n_frames + 1
                self._lost = self._above = 0
                self.div_from = self.boot_start + tm.settle_frames
                self.b_on = False                # B-WFS modes back to the R-WFS until acq_end,
                self.switch_frame = max(self.switch_frame, self.acq_end)   # then its gate again
                event = FrameEvent.RELOCK
        if k >= self.div_from:
            self._above = self._above + 1 if residual_rad > tm.divergence_rad else 0
            if self._above >= tm.divergence_frames:
                self.reason = (f"residual {residual_rad:.2f} rad RMS at 1600 nm above {tm.divergence_rad:g} rad "
                               f"for {self._above / tm.rate_hz * 1e3:.1f} ms (t={t:.4f} s)")
                return FrameEvent.DIVERGED
        return event

    @property
    def modulated_fraction(self) -> float:
        return self.n_modulated / self.timing.n_frames

    @property
    def t_bwfs_switch_s(self) -> float:
        return float("nan") if self.bwfs_switch_frame is None else self.bwfs_switch_frame * (1.0 / self.timing.rate_hz)
