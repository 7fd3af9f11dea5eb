"""The acquisition sequencer and the modal integrator on their own, without optics.

Numbers are frame indices computed by hand from the timing below (4 kHz frames): a 30-frame
modulated bootstrap, a 10-frame gain ramp, the B-WFS switch at frame 50, optical-gain
updates every 20 frames, divergence after 5 frames above 1 rad, loss of lock after 3 frames
above 0.8 rad.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ristretto_grid.control.controllers import ModalIntegrator
from ristretto_grid.control.laws import make_law
from ristretto_grid.control.sequence import AcquisitionSequencer, FrameEvent, SequenceTiming


def _timing(**kw) -> SequenceTiming:
    t = SequenceTiming(n_frames=400, n_modes=100, bootstrap_frames=30, ramp_frames=10, ramp_factor=0.3,
                       ramp_mode_fraction=0.1, switch_frame=50, og_update_frames=20, grace_frames=30 + 80,
                       settle_frames=80, divergence_rad=1.0, divergence_frames=5, relock_rad=0.8,
                       relock_frames=3, max_relocks=2, conv_frame=130, conv_s=130 / 4000, rate_hz=4000.0)
    return dataclasses.replace(t, **kw)


def _run(seq, n, residual=lambda k: 0.1, rwfs_gate=None, bwfs_gate=None):
    plans, events = [], []
    for k in range(n):
        plans.append(seq.plan(k, rwfs_gate, bwfs_gate))
        ev = seq.after_frame(k, residual(k))
        events.append(ev)
        if ev is FrameEvent.DIVERGED:
            break
    return plans, events


def test_bootstrap_handover_and_bwfs_switch():
    seq = AcquisitionSequencer(_timing())
    plans, events = _run(seq, 200)
    mod = [p.modulated for p in plans]
    assert mod[:30] == [True] * 30 and not any(mod[30:])
    # modulated ramp over the first third of the bootstrap (10 frames): 0.3 -> 1
    assert plans[0].ramp == pytest.approx(0.3) and plans[5].ramp == pytest.approx(0.65)
    assert plans[10].ramp == 1.0 and plans[29].ramp == 1.0
    # after the hand-over the unmodulated gains ramp again over ramp_frames, all modes on
    assert plans[30].ramp == pytest.approx(0.3) and plans[35].ramp == pytest.approx(0.65)
    assert plans[40].ramp == 1.0 and all(p.n_ramp_modes is None for p in plans)
    b = [p.b_active for p in plans]
    assert not any(b[:50]) and all(b[50:])
    assert seq.t_bwfs_switch_s == pytest.approx(50 / 4000)
    # optical-gain updates every 20 frames from the grace period (frame 110) on
    assert [p.k for p in plans if p.update_optical_gains] == [110, 130, 150, 170, 190]
    assert [p.averaging for p in plans].index(True) == 130
    assert all(e is FrameEvent.CONTINUE for e in events) and seq.modulated_fraction == 30 / 400


def test_no_bootstrap_ramps_gains_and_modes():
    seq = AcquisitionSequencer(_timing(bootstrap_frames=0, grace_frames=80))
    plans, _ = _run(seq, 12)
    assert not any(p.modulated for p in plans)
    # modes grow from 10 % to all over the 10-frame ramp: int(100 (0.1 + 0.9 k / 10))
    assert [p.n_ramp_modes for p in plans[:10]] == [10, 19, 28, 37, 46, 55, 64, 73, 82, 91]
    assert plans[10].n_ramp_modes is None and plans[10].ramp == 1.0


def test_gates_hold_the_handovers():
    seq = AcquisitionSequencer(_timing())
    r_calls, b_calls = [], []

    def rwfs_gate():                    # fails twice, then passes: the bootstrap lasts 2 x 20 frames longer
        r_calls.append(True)
        return len(r_calls) > 2

    def bwfs_gate():                    # fails once: the switch moves from 50 to 70, then to 90 (acquisition end)
        b_calls.append(True)
        return len(b_calls) > 1

    plans, _ = _run(seq, 120, rwfs_gate=rwfs_gate, bwfs_gate=bwfs_gate)
    mod = [p.modulated for p in plans]
    assert mod.index(False) == 70 and len(r_calls) == 3
    b = [p.b_active for p in plans]
    assert b.index(True) == 70 and len(b_calls) == 2     # gate checked at 50 (fails) and 70 (passes)


def test_bwfs_waits_for_the_acquisition():
    # a switch due during the bootstrap moves to its end
    seq = AcquisitionSequencer(_timing(switch_frame=10))
    plans, _ = _run(seq, 40, bwfs_gate=lambda: True)
    assert [p.b_active for p in plans].index(True) == 30


def test_loss_of_lock_reacquires_then_stays_modulated():
    tm = _timing(max_relocks=2)
    seq = AcquisitionSequencer(tm)
    # lock lost from frame 60 (after the hand-over ramp ends at 40): 3 frames -> relock at 62
    res = lambda k: 0.9 if 60 <= k < 63 or 150 <= k < 153 else 0.1     # noqa: E731
    plans, events = _run(seq, 400, residual=res)
    relocks = [k for k, e in enumerate(events) if e is FrameEvent.RELOCK]
    assert relocks == [62, 152]
    mod = [p.modulated for p in plans]
    # first re-acquisition: modulated 63..92, B-WFS back only from 93 (its switch was at 50)
    assert all(mod[63:93]) and not mod[93]
    b = [p.b_active for p in plans]
    assert b[61] and not any(b[63:93]) and b[93]
    # the second (max_relocks-th) is final: modulated from 153 to the end
    assert all(mod[153:]) and seq.n_relocks == 2
    assert seq.modulated_fraction == pytest.approx((30 + 30 + (400 - 153)) / 400)


def test_divergence_after_grace_and_nonfinite():
    seq = AcquisitionSequencer(_timing(max_relocks=0))
    _, events = _run(seq, 400, residual=lambda k: 2.0 if k >= 200 else 0.1)
    assert events[-1] is FrameEvent.DIVERGED and len(events) == 205      # 5 frames above, from 200
    assert "rad RMS at 1600 nm above 1 rad" in seq.reason
    # with re-acquisitions: relock at 202 and 245 (3 frames above 0.8 rad once the ramp after the
    # new bootstrap 203-232 is over), the second is final; the check pauses 80 frames: 326 + 5
    seq = AcquisitionSequencer(_timing(max_relocks=2))
    _, events = _run(seq, 400, residual=lambda k: 2.0 if k >= 200 else 0.1)
    assert [k for k, e in enumerate(events) if e is FrameEvent.RELOCK] == [202, 245]
    assert events[-1] is FrameEvent.DIVERGED and len(events) == 331
    # before the grace period a large residual is tolerated (relock disabled here)
    seq = AcquisitionSequencer(_timing(max_relocks=0))
    _, events = _run(seq, 120, residual=lambda k: 2.0 if k < 100 else 0.1)
    assert FrameEvent.DIVERGED not in events
    seq = AcquisitionSequencer(_timing())
    assert seq.after_frame(3, math.nan) is FrameEvent.DIVERGED and "non-finite" in seq.reason


# ------------------------------------------------------------------------------ integrator
def test_integrator_delay_line_and_gains():
    """Measurement of frame k acts from frame k + d; a <- (1 - leak) a + g m."""
    for d in (1, 2, 3):
        c = ModalIntegrator(3, d, np.array([0.5, 1.0, 2.0]))
        applied = []
        for k in range(6):
            applied.append(c.applied_m().copy())
            c.step(np.array([1.0, 1.0, 1.0]) if k == 0 else np.zeros(3), np.ones(3), False)
        first = next(i for i, a in enumerate(applied) if a.any())
        assert first == d
        np.testing.assert_array_equal(applied[d], [0.5, 1.0, 2.0])
    c = ModalIntegrator(2, 1, np.ones(2), leak=0.1)
    c.step(np.array([1.0, 2.0]), np.ones(2), False)
    c.step(np.zeros(2), np.ones(2), False)
    np.testing.assert_allclose(c.state_m(), [0.9, 1.8])


def test_integrator_bwfs_gains_scale_and_compensation():
    c = ModalIntegrator(4, 1, np.full(4, 1.0), gains_b=np.full(2, 0.5), b_modes=slice(0, 2))
    m = np.ones(4)
    c.step(m, np.array([0.3, 0.3, 0.3, 0.0]), False)            # R-WFS on every mode, ramp 0.3, mode 3 off
    np.testing.assert_allclose(c.state_m(), [0.3, 0.3, 0.3, 0.0])
    c.reset()
    c.step(m, np.array([1.0, 1.0, 0.3, 0.3]), True, compensation=np.array([2.0, 2.0, 1.5, 1.5]))
    np.testing.assert_allclose(c.state_m(), [1.0, 1.0, 0.45, 0.45])   # B: 0.5 x 2; R: 0.3 x 1.5
    c.reset()
    assert not c.state_m().any() and not c.applied_m().any()


def test_controller_from_config():
    from ristretto_grid.config import as_structured, compose

    cfg = as_structured(compose(["xao=baseline"]))
    c = make_law(cfg.xao, 50, slice(0, 20))
    assert c.delay_frames == 2 and np.all(c.gains == 0.4) and np.all(c.gains_b == 0.5)
    with pytest.raises(ValueError):
        ModalIntegrator(3, 0, np.ones(3))
    with pytest.raises(ValueError):
        ModalIntegrator(3, 1, np.ones(2))
