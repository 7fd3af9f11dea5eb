"""Dead HODM actuators and their consequences (optics/dm.py, optics/modes.py)."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import RunConfig
from ristretto_grid.optics import modes as M
from ristretto_grid.optics.dm import HODM
from ristretto_grid.optics.pupil import make_pupil
from fft_screens import fft_screens


@pytest.fixture(scope="module")
def pupil64():
    return make_pupil(64)


@pytest.fixture(scope="module")
def pupil32():
    return make_pupil(32)


def _nearest(dm, x, y):
    k = int(np.argmin(np.hypot(dm.positions_m[:, 0] - x, dm.positions_m[:, 1] - y)))
    return k, int(dm.active[k])


def test_dead_actuator_raises_the_fitting_error_locally(pupil64):
    """Fit of von Karman maps (r0 = 0.15 m at 500 nm, L0 = 20 m; 8 maps) by a 21 x 21 HODM, actuator
    at (1.6, 1.2) m dead: the residual within one pitch of it grows, the residual more
    than 3 pitches away does not change; the dead actuator's command is 0."""
    p = pupil64
    h0 = HODM(p, n_across=21)
    k, dev = _nearest(h0, 1.6, 1.2)
    h1 = HODM(p, n_across=21, dead_actuators=[dev])
    assert list(h1.dead) == [k] and list(h1.dead_device) == [dev]
    maps = fft_screens(64, 8.0, 0.15, 20.0, 4, np.random.default_rng(1)) * 500e-9 / (2 * np.pi)
    x, y = np.asarray(p.grid.x), np.asarray(p.grid.y)
    r = np.hypot(x - h0.positions_m[k, 0], y - h0.positions_m[k, 1])
    lit = p.transmission > 0.5
    near, far = (r < h0.pitch_m) & lit, (r > 3 * h0.pitch_m) & lit
    rms = {}
    for name, h in (("live", h0), ("dead", h1)):
        c = h.fit_commands(maps)
        res = maps - h.opd_m(c)
        rms[name] = [np.sqrt(np.mean(res[:, m] ** 2)) for m in (near, far)]
        if name == "dead":
            assert np.all(c[:, k] == 0)
    assert rms["dead"][0] > 1.5 * rms["live"][0]
    assert rms["dead"][1] == pytest.approx(rms["live"][1], rel=0.01)


def test_kl_modes_have_zero_command_on_dead_actuators(pupil32):
    h0 = HODM(pupil32, n_across=13)
    ks = [_nearest(h0, 0.8, 1.5), _nearest(h0, -2.0, -0.7)]
    h1 = HODM(pupil32, n_across=13, dead_actuators=[d for _, d in ks])
    kl0 = M.kl_basis(pupil32, h0, 100, 20.0, dtype=np.float64, cache=False)
    kl1 = M.kl_basis(pupil32, h1, 100, 20.0, dtype=np.float64, cache=False)
    for k, _ in ks:
        assert np.all(kl1.m2c[k] == 0)
        assert np.any(kl0.m2c[k] != 0)
    w = pupil32.transmission
    G = (kl1.modes * w) @ kl1.modes.T / w.sum()
    assert np.max(np.abs(G - np.eye(100))) < 1e-6                       # still orthonormal, piston-free
    assert np.max(np.abs(kl1.modes @ w / w.sum())) < 1e-10
    np.testing.assert_allclose(h1.opd_m(kl1.m2c.T), kl1.modes, atol=1e-6)   # modes = live actuators' OPD
    # own cache key (the dead set is in the DM identity; unchanged without dead actuators)
    assert kl1.key != kl0.key and "dead" not in h0.identity() and h1.identity()["dead"] == sorted(d for _, d in ks)
    # the variance the DM can no longer take lowers the captured KL variance
    assert kl1.variances.sum() < kl0.variances.sum()
    # all live directions: one fewer per dead actuator
    with pytest.raises(ValueError, match="live actuators"):
        M.kl_basis(pupil32, h1, h1.n_act - 2, 20.0, cache=False)


def test_random_dead_actuators_seeded_on_the_pupil(pupil64):
    a = HODM(pupil64, n_across=21, dead_actuators=[112], n_dead_random=5, dead_seed=3)
    b = HODM(pupil64, n_across=21, dead_actuators=[112], n_dead_random=5, dead_seed=3)
    c = HODM(pupil64, n_across=21, dead_actuators=[112], n_dead_random=5, dead_seed=4)
    assert a.dead_random == b.dead_random and a.dead_random != c.dead_random
    assert len(a.dead_random) == 5 and 112 not in a.dead_random
    assert sorted(a.dead_device.tolist()) == sorted([112, *a.dead_random]) and a.dead.size == 6
    n = pupil64.n_px
    for dev in a.dead_random:                                           # centred on an illuminated pixel
        k = int(np.nonzero(a.active == dev)[0][0])
        ix, iy = [int(round((v + 4.0) / pupil64.pixel_m - 0.5)) for v in a.positions_m[k]]
        assert pupil64.transmission[iy * n + ix] > 0.5
    assert a.dead_record() == {"dead_actuators": sorted([112, *a.dead_random]), "dead_value_m": 0.0}
    with pytest.raises(ValueError, match="candidate"):
        HODM(pupil64, n_across=21, n_dead_random=10_000)


def test_dead_actuators_stuck_at_a_stroke_value(pupil64):
    v = 0.4e-6
    for dyn in (False, True):
        h = HODM(pupil64, n_across=21, dead_actuators=[288], dead_value_m=v, dynamics=dyn, frame_dt_s=1 / 4000)
        k = int(h.dead[0])
        assert h.position_m[k] == v                                     # from construction
        rng = np.random.default_rng(0)
        for _ in range(5):
            h.step(rng.standard_normal(h.n_act) * 1e-7)
            assert h.position_m[k] == v
        h.reset()
        assert h.position_m[k] == v and np.count_nonzero(h.position_m) == 1
        # the stuck actuator's OPD: 2 x v at its centre (IF peak 1; neighbours' tails at 0)
        opd = h.current_opd_m()
        x0, y0 = h.positions_m[k]
        px = int(np.argmin(np.hypot(np.asarray(pupil64.grid.x) - x0, np.asarray(pupil64.grid.y) - y0)))
        assert opd[px] == pytest.approx(2 * v * np.exp(-0.5 * (np.hypot(pupil64.grid.x[px] - x0, pupil64.grid.y[px] - y0)
                                                               / h.sigma_m) ** 2), rel=1e-5)
        assert h.fit_commands(opd.astype(np.float64))[k] == 0.0           # fits ignore it
    with pytest.raises(ValueError, match="dead_value_m"):
        HODM(pupil64, n_across=21, dead_actuators=[288], dead_value_m=2e-6)


def test_dead_actuators_from_config(pupil64):
    cfg = RunConfig()
    cfg.fidelity.hodm_actuators = 21
    cfg.dm.dead_actuators = [288]
    cfg.dm.n_dead_random = 2
    cfg.dm.dead_seed = 9
    cfg.dm.dead_value_m = -0.1e-6
    h = HODM.from_config(cfg.dm, cfg.fidelity, pupil64, cfg.xao.rate_hz)
    assert h.dead.size == 3 and 288 in h.dead_device and h.dead_value_m == -0.1e-6
    assert h.dead_random == HODM(pupil64, n_across=21, n_dead_random=2, dead_seed=9,
                                 dead_actuators=[288]).dead_random
