"""Tests of the deformable mirrors (ristretto_grid.optics.dm), SPEC sections 2 and 9."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import RunConfig
from ristretto_grid.optics.dm import HODM, LODM, alpao_active, bench_dm
from ristretto_grid.optics.pupil import make_circular_pupil, make_pupil
from fft_screens import fft_screens


@pytest.fixture(scope="module")
def pupil48():
    return make_pupil(48)


@pytest.fixture(scope="module")
def hodm17(pupil48):
    return HODM(pupil48, n_across=17)


# --------------------------------------------------------------------------- geometry / IFs
def test_influence_function_shape_and_coupling(pupil48, hodm17):
    dm = hodm17
    # sigma from the coupling definition: IF(pitch) = coupling
    assert np.exp(-0.5 * (dm.pitch_m / dm.sigma_m) ** 2) == pytest.approx(0.15, rel=1e-12)
    assert dm.pitch_m == pytest.approx(8.0 / 16)
    # one poke: OPD = 2 x Gaussian of peak 1 around the actuator (inside the cutoff)
    k = dm.n_act // 2
    c = np.zeros(dm.n_act)
    c[k] = 1e-7
    opd = dm.opd_m(c).astype(np.float64)
    x0, y0 = dm.positions_m[k]
    dx, dy = pupil48.grid.x - x0, pupil48.grid.y - y0
    inside = (np.abs(dx) <= 3 * dm.pitch_m) & (np.abs(dy) <= 3 * dm.pitch_m)
    expected = 2e-7 * np.exp(-0.5 * (dx ** 2 + dy ** 2) / dm.sigma_m ** 2)
    np.testing.assert_allclose(opd[inside], expected[inside], rtol=1e-6, atol=1e-13)
    assert np.all(opd[~inside] == 0)


def test_separable_equals_sparse(hodm17):
    rng = np.random.default_rng(3)
    c = rng.standard_normal(hodm17.n_act) * 1e-7
    a = hodm17.opd_m(c)
    b = 2.0 * (hodm17.influence @ c)
    assert a.dtype == np.float32 and hodm17.influence.dtype == np.float32
    assert np.max(np.abs(a - b)) < 1e-6 * np.max(np.abs(b))
    out = np.empty_like(a)
    assert hodm17.opd_m(c, out=out) is out
    np.testing.assert_array_equal(out, a)
    C = rng.standard_normal((3, hodm17.n_act)) * 1e-7     # batched
    np.testing.assert_allclose(hodm17.opd_m(C)[1], hodm17.opd_m(C[1]), rtol=1e-5, atol=1e-14)


def test_active_selection(pupil48):
    dm = HODM(pupil48, n_across=17, min_illumination=0.02)   # a low threshold: the rim actuators too
    r = np.hypot(*dm.positions_m.T)
    iy, ix = np.divmod(np.arange(17 * 17), 17)
    xa = (ix - 8) * dm.pitch_m
    ya = (iy - 8) * dm.pitch_m
    ra = np.hypot(xa, ya)
    # every actuator centred well inside the illuminated annulus is kept
    must = np.nonzero((ra < 3.9) & (ra > 0.6 + dm.pitch_m))[0]
    assert np.all(np.isin(must, dm.active))
    # none centred beyond ~1.5 pitch outside the edge (illumination << 2 %)
    assert np.all(r < 4.0 + 1.5 * dm.pitch_m)
    assert HODM(pupil48, n_across=17, min_illumination=0.3).n_act < dm.n_act


def test_bench_dm_at_paper_size():
    # the benchmark runs at 120 px / 41 x 41 and applies the full paper HODM; its speed is
    # measured by the benchmarks, not asserted (separable == sparse: test_separable_equals_sparse)
    t = bench_dm(120, 41, repeat=300, rounds=5)
    assert set(t) == {"separable_ms", "sparse_ms", "n_act"}
    assert t["n_act"] > 1200


# --------------------------------------------------------------------------- stroke / dead
def test_stroke_clipping_and_count(hodm17):
    dm = HODM(hodm17.pupil, n_across=17, stroke_m=3.5e-6)
    c = np.zeros(dm.n_act)
    c[:5] = 2.0e-6          # > 1.75 um
    c[5:8] = -3.0e-6
    c[8] = 1.7e-6           # inside
    n = dm.step(c)
    assert n == 8 and dm.n_clipped == 8
    assert np.all(dm.position_m[:5] == 1.75e-6) and np.all(dm.position_m[5:8] == -1.75e-6)
    assert dm.position_m[8] == 1.7e-6
    assert dm.step(np.zeros(dm.n_act)) == 0


def test_dead_actuators_stay_at_zero(hodm17):
    dev = [int(hodm17.active[10]), int(hodm17.active[40]), 0]   # device 0 lies outside the pupil
    for dyn in (False, True):
        dm = HODM(hodm17.pupil, n_across=17, dead_actuators=dev, dynamics=dyn, frame_dt_s=1 / 4000)
        assert list(dm.dead) == [10, 40]
        c = np.full(dm.n_act, 5e-6)            # all clipped, dead ones not counted
        for _ in range(20):
            n = dm.step(c)
        assert n == dm.n_act - 2
        assert np.all(dm.position_m[[10, 40]] == 0)
        assert np.all(dm.current_opd_m() >= 0)


# --------------------------------------------------------------------------- dynamics
@pytest.mark.parametrize("rate_hz", [1500.0, 2000.0, 4000.0])
def test_second_order_step_response(hodm17, rate_hz):
    dm = HODM(hodm17.pupil, n_across=17, dynamics=True, resonance_hz=4000.0, damping=0.99)
    dt = 1.0 / rate_hz
    u = np.full(dm.n_act, 1e-6)
    w = 2 * np.pi * 4000.0
    z = 0.99
    wd = w * np.sqrt(1 - z ** 2)
    xs = []
    for k in range(1, int(0.01 / dt) + 1):
        dm.step(u, dt)
        xs.append(dm.position_m[0] / 1e-6)
        t = k * dt
        # exact continuous step response of the underdamped 2nd-order system at the samples
        exact = 1 - np.exp(-z * w * t) * (np.cos(wd * t) + z / np.sqrt(1 - z ** 2) * np.sin(wd * t))
        assert xs[-1] == pytest.approx(exact, abs=1e-9)
    xs = np.array(xs)
    assert xs.max() < 1.01                    # no overshoot > 1 % (theory: exp(-22))
    assert abs(xs[-1] - 1) < 1e-6             # settled after 10 ms
    assert np.allclose(dm.position_m, 1e-6, rtol=1e-6)


def test_second_order_stable_at_any_rate(hodm17):
    rng = np.random.default_rng(1)
    for rate in (100.0, 1500.0, 4000.0, 1e5):
        dm = HODM(hodm17.pupil, n_across=17, dynamics=True, frame_dt_s=1.0 / rate)
        for _ in range(300):
            dm.step(rng.uniform(-1.75e-6, 1.75e-6, dm.n_act))
        assert np.all(np.abs(dm.position_m) < 1.75e-6 * 1.01)
        # eigenvalues of the discrete state matrix inside the unit circle
        A = dm.discretisation(1.0 / rate)[:, :2]
        assert np.max(np.abs(np.linalg.eigvals(A))) < 1.0


def test_infinite_bandwidth_default(hodm17):
    dm = HODM(hodm17.pupil, n_across=17)
    c = np.linspace(-1e-6, 1e-6, dm.n_act)
    dm.step(c, 1e-3)
    np.testing.assert_array_equal(dm.position_m, c)


# --------------------------------------------------------------------------- LODM
def test_lodm_layout(pupil48):
    assert alpao_active(11).size == 97
    lo = LODM(pupil48)
    assert lo.n_act == 97 and lo.pitch_m == pytest.approx(0.8)
    assert lo.stroke_m == 40e-6


@pytest.mark.parametrize("rate_hz", [4000.0, 3000.0])
def test_lodm_linear_rise_time(pupil48, rate_hz):
    lo = LODM(pupil48, rise_time_s=1e-3)
    dt = 1.0 / rate_hz
    target = np.full(lo.n_act, 2e-6)
    t, frac = 0.0, []
    for k in range(8):
        lo.step(target, dt)          # same command each frame: the ramp must not restart
        t += dt
        frac.append(lo.position_m[0] / 2e-6)
        assert frac[-1] == pytest.approx(min(t / 1e-3, 1.0), abs=1e-12)
    if rate_hz == 4000.0:            # frames end at 0.25, 0.5, 0.75, 1.0 ms
        assert frac[1] == pytest.approx(0.5) and frac[3] == pytest.approx(1.0)
    # a new command mid-ramp restarts from where the mirror is
    lo.reset()
    lo.step(target, 0.5e-3)
    lo.step(np.zeros(lo.n_act), 0.25e-3)     # from 1 um towards 0: after 0.25 ms -> 0.75 um
    assert lo.position_m[0] == pytest.approx(0.75e-6)
    lo.step(None, 1e-3)
    assert lo.position_m[0] == 0.0


def test_lodm_stroke(pupil48):
    lo = LODM(pupil48)
    c = np.zeros(lo.n_act)
    c[3] = 30e-6
    assert lo.step(c, 2e-3) == 1
    assert lo.position_m[3] == 20e-6


# --------------------------------------------------------------------------- fitting

def _missing_variance(dx, r0):
    """Kolmogorov variance [rad^2] beyond the pixel-Nyquist square |fx|,|fy| > 1/(2 dx)."""
    fn = 1 / (2 * dx)
    f = np.linspace(-40 * fn, 40 * fn, 4001)
    df = f[1] - f[0]
    fx, fy = np.meshgrid(f, f)
    psd = 0.022896 * r0 ** (-5 / 3) * (fx ** 2 + fy ** 2 + 1e-30) ** (-11 / 6)
    outside = (np.abs(fx) > fn) | (np.abs(fy) > fn)
    grid_part = np.sum(psd[outside]) * df * df
    beyond = 0.022896 * r0 ** (-5 / 3) * 2 * np.pi * 0.6 * (40 * fn) ** (-5 / 3)  # |f| > 40 fn
    return grid_part + beyond


def test_fitting_error_coefficient():
    # SPEC 9: DM fitting error sigma^2 = a (d/r0)^(5/3), a ~ 0.23-0.28 (Gaussian IFs, LS fit);
    # brief: 0.2 < a < 0.35. Piston and tip-tilt are removed from the screens first: a Gaussian
    # IF lattice leaves a ~1 % print-through ripple on large-scale shapes, which scales with
    # (D/r0)^(5/3), not with the fitting error. The screens are band-limited to the pixel
    # Nyquist square; the Kolmogorov variance beyond it (which no DM fits) is added back.
    pupil = make_circular_pupil(64)
    dm = HODM(pupil, n_across=17)                 # 4 px per pitch
    r0 = dm.pitch_m
    rng = np.random.default_rng(2)
    ph = fft_screens(64, 8.0, r0, 1e4, 12, rng)
    w = pupil.transmission
    N = w.sum()
    basis = np.array([np.ones_like(w), pupil.grid.x, pupil.grid.y]).T
    coef = np.linalg.solve((basis * w[:, None]).T @ basis, (basis * w[:, None]).T @ ph.T)
    ph = ph - (basis @ coef).T
    c = dm.fit_commands(ph, regularisation=1e-3)
    res = ph - dm.opd_m(c).astype(np.float64)
    res -= ((res * w).sum(1) / N)[:, None]
    var = (res ** 2 * w).sum(1) / N
    a = (var.mean() + _missing_variance(pupil.pixel_m, r0)) / (dm.pitch_m / r0) ** (5 / 3)
    assert 0.2 < a < 0.35, a          # fitted + beyond-Nyquist variance


def test_fit_recovers_dm_shapes(hodm17):
    rng = np.random.default_rng(5)
    c = rng.standard_normal(hodm17.n_act) * 1e-8
    opd = hodm17.opd_m(c)
    c_fit = hodm17.fit_commands(opd, regularisation=1e-9)
    w = hodm17.pupil.transmission
    err = hodm17.opd_m(c_fit) - opd
    assert np.sqrt(np.sum(w * err ** 2) / np.sum(w * opd ** 2)) < 1e-3


def test_projection_from_hodm_to_lodm(pupil48, hodm17):
    lo = LODM(pupil48)
    P = lo.projection_from(hodm17)
    assert P.shape == (97, hodm17.n_act)
    rng = np.random.default_rng(6)
    c = rng.standard_normal(hodm17.n_act) * 1e-8
    np.testing.assert_allclose(P @ c, lo.fit_commands(hodm17.opd_m(c).astype(np.float64)), rtol=1e-4,
                               atol=1e-6 * np.max(np.abs(P @ c)))


def test_from_config(pupil48):
    cfg = RunConfig()
    cfg.fidelity.hodm_actuators = 25
    cfg.dm.dead_actuators = [300]
    cfg.dm.hodm_dynamics = True
    h = HODM.from_config(cfg.dm, cfg.fidelity, pupil48, cfg.xao.rate_hz)
    assert h.n_across == cfg.fidelity.hodm_actuators == 25
    assert h.coupling == 0.15 and h.stroke_m == 3.5e-6 and h.dynamics
    assert h.frame_dt_s == pytest.approx(1 / 4000.0)
    assert h.dead_actuators == (300,)
    assert h.min_illumination == cfg.dm.hodm_min_illumination
    lo = LODM.from_config(cfg.dm, cfg.fidelity, pupil48)
    assert lo.n_act == 97 and lo.rise_time_s == 1e-3 and lo.coupling == 0.3
