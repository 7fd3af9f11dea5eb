"""Control laws (optimized modal gains, predictive control) on the modal bench.

Numbers from theory: the integrator's stability limit g_max(d) = 2 sin(pi / (2 (2d - 1))),
its noise gain g / (2 - g) at d = 1, its rejection |E(f)| on a sinusoid, the optimal gain of an
AR(1) disturbance in white noise computed from the exact PSD, the exact 2-tap d-step predictor
of a sinusoid. No optics: :mod:`ristretto_grid.control.modal_sim` runs the loop's frame order
on modal time series.
"""
from __future__ import annotations

import time

import numpy as np
import pytest

import control_acceptance as acc
from scipy import linalg, signal
from scipy.signal import lfilter
from threadpoolctl import threadpool_limits

from ristretto_grid import servo
from ristretto_grid.config import ConfigError, as_structured, compose
from ristretto_grid.control import modal_gains as mg
from ristretto_grid.control import predictor as pr
from ristretto_grid.control.controllers import ModalIntegrator
from ristretto_grid.control.laws import make_law
from ristretto_grid.control.modal_sim import ar2_series, frozen_flow_modes, run_modal_loop
from ristretto_grid.control.telemetry import PolTelemetry


# --------------------------------------------------------------------------- transfer functions
def test_max_stable_gain_closed_form():
    # pure integrator with a d-frame delay: poles of z^d - z^(d-1) + g, stable for g < 2 sin(pi/(2(2d-1)))
    assert servo.max_stable_gain(1) == pytest.approx(2.0, abs=1e-8)
    assert servo.max_stable_gain(2) == pytest.approx(1.0, abs=1e-8)
    for d in range(1, 6):
        g = servo.max_stable_gain(d)
        assert g == pytest.approx(2 * np.sin(np.pi / (2 * (2 * d - 1))), abs=1e-8)
        assert servo.is_stable(0.999 * g, d) and not servo.is_stable(1.001 * g, d)
    # with a leak l: d = 1 pole 1 - l - g -> g_max = 2 - l; d = 2 complex poles of modulus sqrt(g) -> 1
    assert servo.max_stable_gain(1, 0.05) == pytest.approx(1.95, abs=1e-8)
    assert servo.max_stable_gain(2, 0.05) == pytest.approx(1.0, abs=1e-8)


def _noise_gain_lyapunov(gain, delay_frames, leak=0.0):
    """Oracle: ``<|H|^2> = C W C^T``, ``W`` the solution of the discrete Lyapunov equation
    ``W = A W A^T + B B^T`` of the controllable canonical form of ``H`` (exact, any delay)."""
    d = int(delay_frames)
    a = np.zeros(d + 1)                      # 1 + a_1 z^-1 + ... + a_d z^-d
    a[0] = 1.0
    a[1] -= 1.0 - leak
    a[d] += gain
    A = np.zeros((d, d))
    A[0] = -a[1:]
    A[1:, :-1] = np.eye(d - 1)
    B = np.zeros((d, 1))
    B[0, 0] = 1.0
    C = np.zeros((1, d))
    C[0, d - 1] = gain
    W = linalg.solve_discrete_lyapunov(A, B @ B.T)
    return float((C @ W @ C.T)[0, 0])


def test_transfer_functions_against_oracles():
    f = np.linspace(0, 2000, 401)
    for d, g, leak in ((1, 1.0, 0.0), (2, 0.4, 0.0), (3, 0.3, 0.01), (2, 0.7, 0.002)):
        zinv = np.exp(-2j * np.pi * f / 4000.0)
        e = (1 - (1 - leak) * zinv) / (1 - (1 - leak) * zinv + g * zinv ** d)
        c = servo.Integrator(4000.0, d, g, leak)
        np.testing.assert_allclose(servo.rejection(f / 4000.0, g, d, leak), e, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(c.rejection(f), e, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(servo.rejection2(f / 4000.0, g, d, leak), np.abs(e) ** 2, rtol=1e-10, atol=1e-12)
        assert servo.noise_gain(g, d, leak) == pytest.approx(_noise_gain_lyapunov(g, d, leak), rel=1e-6)
        assert c.noise_gain == servo.noise_gain(g, d, leak)
    for g in (0.05, 0.5, 1.0, 1.5):        # d = 1: sum h^2 = g / (2 - g)
        assert servo.noise_gain(g, 1) == pytest.approx(g / (2 - g), rel=1e-12)
    assert servo.noise_gain(1.2, 2) == np.inf


@pytest.mark.parametrize("d,g", [(1, 1.0), (2, 0.4), (3, 0.25)])
def test_integrator_delay_convention(d, g):
    # A sinusoid through the controller + delay line leaves |E(f)| of it (the transfer function
    # written with 'a measurement of frame k acts from frame k + d'), to 0.5 %.
    rate, f0, n = 2000.0, 37.0, 4000
    t = np.arange(n) / rate
    phi = np.sin(2 * np.pi * f0 * t)[:, None]
    res = run_modal_loop(ModalIntegrator(1, d, g, [], (0, 0)), phi)
    amp = np.sqrt(2 * np.mean(res.residual_m[n // 2:, 0] ** 2))
    assert amp == pytest.approx(abs(servo.rejection(f0 / rate, g, d)), rel=5e-3)


def test_welch_matches_scipy():
    x = np.random.default_rng(3).standard_normal((400, 7))
    for nps in (200, 128, 77):
        f, p = mg.pol_psd(x, 4000.0, nps)
        f2, p2 = signal.welch(x, fs=4000.0, window="hann", nperseg=nps, noverlap=nps // 2, detrend="constant", axis=0)
        np.testing.assert_allclose(f, f2)
        np.testing.assert_allclose(p, p2.T, rtol=1e-10)


# --------------------------------------------------------------------------- gain optimisation
def _ar1_optimum(a, q, r, rate, d, grid):
    """Exact residual variance of an AR(1) disturbance (innovation variance q) with white noise
    r, from the exact one-sided PSD 2 q / (rate |1 - a e^{-iw}|^2) on a fine grid."""
    f = np.concatenate([np.linspace(0, 50, 5001), np.linspace(50.05, rate / 2, 4000)])
    s = 2 * q / (rate * np.abs(1 - a * np.exp(-2j * np.pi * f / rate)) ** 2)
    e2 = np.abs(servo.rejection(f[:, None] / rate, grid[None, :], d)) ** 2
    lag = np.trapezoid(s[:, None] * e2, f, axis=0)
    return lag + r * np.array([servo.noise_gain(g, d) for g in grid])


@pytest.mark.parametrize("d,method", [(1, "replay"), (2, "replay"), (1, "psd"), (2, "psd")])
def test_optimal_gain_matches_theory(d, method):
    # AR(1) disturbance (pole 0.995 at 4 kHz: a ~3 Hz corner) in white noise of 3x its innovation
    # std: the gain found from a 2 s POL series (Welch PSD + noise plateau) is the exact optimum
    # to 10 %, and its predicted residual is the closed-loop residual to 5 %.
    rate, a, n, m = 4000.0, 0.995, 8000, 4
    q, r = 1.0, 9.0

    rng = np.random.default_rng(5)
    phi = lfilter([1.0], [1.0, -a], rng.standard_normal((n, m)) * np.sqrt(q), axis=0)
    pol = phi + rng.standard_normal((n, m)) * np.sqrt(r)
    opt = mg.optimize_gains(pol, rate, d, gain_margin=1.0, n_grid=200, method=method)
    grid = servo.gain_grid(d, 0.0, 1.0, 300)
    exact = _ar1_optimum(a, q, r, rate, d, grid)
    g_true = grid[np.argmin(exact)]
    assert np.median(opt.noise_var_m2) == pytest.approx(r, rel=0.1)
    np.testing.assert_allclose(opt.gains, g_true, rtol=0.1)      # measured: 0.277 vs 0.281 (d=1), 0.225-0.233 vs 0.223 (d=2)
    # closed loop at the found gain on a fresh realisation
    g = float(np.median(opt.gains))
    ctl = ModalIntegrator(m, d, g, [], (0, 0))
    phi2 = lfilter([1.0], [1.0, -a], np.random.default_rng(6).standard_normal((20000, m)), axis=0)
    res = run_modal_loop(ctl, phi2, np.sqrt(r), np.random.default_rng(7))
    sim = np.mean(res.residual_var_m2(2000))
    pred = np.interp(g, grid, exact)
    assert sim == pytest.approx(pred, rel=0.05)                   # measured: 1.3-1.4 %


@pytest.mark.parametrize("noise_m", [3e-9, 10e-9, 30e-9])
def test_replay_cost_matches_the_running_loop(noise_m):
    # The replay search on a 0.2 s window picks, per mode, a gain whose true cost (the loop run
    # on the whole 2 s series, measured over that window) is within 2 % of the best gain's.
    m, n, w0, win, d, rate = 8, 4000, 2000, 400, 2, 2000.0
    phi = frozen_flow_modes(m, n, rate, seed=2) + noise_m * np.random.default_rng(0).standard_normal((n, m))
    grid = servo.gain_grid(d, 0.0, 2.0, 40)
    big = np.repeat(grid[:, None], m, axis=1)
    a = np.zeros(big.shape)
    ring = np.zeros((d,) + big.shape)
    acc = np.zeros(big.shape)
    for k in range(w0 + win):
        e = phi[k] - ring[k % d]
        if k >= w0:
            acc += e * e
        a += big * e
        ring[k % d] = a
    truth = acc / win                                          # (G, M)
    opt = mg.optimize_gains(phi[w0:w0 + win], rate, d)         # replay search on the window only
    # the true cost of the chosen gain, interpolated on the truth's grid (log g)
    cost_pick = np.array([np.interp(np.log(opt.gains[j]), np.log(grid), truth[:, j]) for j in range(m)])
    assert np.all(cost_pick <= 1.02 * truth.min(axis=0)), (opt.gains, grid[np.argmin(truth, axis=0)])
    # and the replayed cost (residual + noise) is the running loop's to 25 % at the optimum
    np.testing.assert_allclose(opt.residual_var_m2 + opt.noise_var_m2, cost_pick, rtol=0.25)


def test_static_noise_optimized_gains_lower_residual():
    # Static flat wavefront, white noise sigma per frame: at g = 1, d = 1 the residual is the
    # noise times its noise gain 1/(2-1) = 1 (theory, 5 %); optimized gains (near 0, no signal)
    # leave a residual at least 5x smaller once they act.
    n, m, sig, rate = 8000, 6, 10e-9, 4000.0
    zero = np.zeros((n, m))
    rf = run_modal_loop(ModalIntegrator(m, 1, 1.0, [], (0, 0)), zero, sig, np.random.default_rng(1))
    assert np.mean(rf.residual_var_m2(n // 2)) == pytest.approx(sig ** 2 * servo.noise_gain(1.0, 1), rel=0.05)
    ctl = mg.OptimizedGainController(m, 1, 1.0, [], (0, 0), rate_hz=rate, update_s=0.05, window_s=0.1)
    ro = run_modal_loop(ctl, zero, sig, np.random.default_rng(1))
    assert ctl.optimizer.n_updates >= 3
    # the optimum on pure noise is g -> 0; on 0.1 s windows the estimate stays below 0.05
    assert np.all(ctl.gains < 0.05), ctl.gains
    assert np.mean(ro.residual_var_m2(n // 2)) < 0.2 * np.mean(rf.residual_var_m2(n // 2))


def test_optimized_gain_falls_with_snr():
    # Same turbulence (AR(2), 15 Hz resonance) on 6 modes, noise std x3 from one mode to the next:
    # the optimized gain decreases strictly with the SNR.
    n, m, rate = 6000, 6, 4000.0
    phi = np.repeat(ar2_series(n, 1, rate, 15.0, q=2.0, std_m=50e-9, seed=2), m, axis=1)
    sig = 1e-9 * 3.0 ** np.arange(m)
    ctl = mg.OptimizedGainController(m, 1, 1.0, [], (0, 0), rate_hz=rate)
    run_modal_loop(ctl, phi, sig, np.random.default_rng(3))
    assert ctl.optimizer.n_updates >= 3
    assert np.all(np.diff(ctl.gains) < 0), ctl.gains
    assert ctl.gains[0] > 0.5 and ctl.gains[-1] < 0.05


@pytest.mark.parametrize("d", [1, 2, 3, 4])
@pytest.mark.parametrize("margin", [1.0, 2.0, 3.0])
def test_optimized_gains_never_exceed_the_bound(d, margin):
    # A very fast, noise-free disturbance wants the highest gain: the optimum sits at the cap.
    rate = 2000.0
    pol = ar2_series(1000, 3, rate, [50.0, 200.0, 400.0], q=1.0, seed=d) + 1e-12 * np.random.default_rng(0).standard_normal((1000, 3))
    opt = mg.optimize_gains(pol, rate, d, gain_margin=margin)
    cap = servo.max_stable_gain(d) / margin
    assert np.all(opt.gains <= cap * (1 + 1e-12))
    assert np.all(opt.gains > 0)
    assert all(servo.is_stable(g, d) for g in opt.gains)


def test_optimized_controller_stable_where_fixed_diverges():
    # Delay 2: fixed gain 1.1 > g_max(2) = 1 diverges; the optimized controller starts from the
    # same fixed gain clipped to the bound and converges; at fixed 0.4 both converge.
    r = acc.modal_runner(n_modes=8, duration_s=0.4)
    out = acc.check_optimized_not_less_stable(r)
    assert out["fixed_1.1"] == "diverged" and out["optimized_1.1"] == "ok"


def test_gains_b_after_handover():
    # Before the B-WFS takes modes 0..3 every update writes `gains`; after, those modes' updates
    # go to `gains_b` only (each WFS keeps its own gains).
    n, m, rate = 3000, 8, 4000.0
    phi = np.repeat(ar2_series(n, 1, rate, 15.0, q=2.0, std_m=50e-9, seed=2), m, axis=1)
    ctl = mg.OptimizedGainController(m, 1, 1.0, [0.5] * 4, (0, 4), rate_hz=rate, update_s=0.05)
    seen = {}

    def b_active(k):
        return k >= 1500

    def snap(k):
        if k == 1499:
            seen["before"] = (ctl.gains.copy(), ctl.gains_b.copy())
        return np.ones(m)

    run_modal_loop(ctl, phi, 20e-9, np.random.default_rng(0), gain_scale=snap, b_active=b_active)
    g_before, gb_before = seen["before"]
    assert np.all(gb_before == 0.5) and not np.allclose(g_before, 1.0)
    assert not np.allclose(ctl.gains_b, 0.5)                    # B-WFS gains optimised after the hand-over
    np.testing.assert_array_equal(ctl.gains[:4], g_before[:4])  # R gains of the B modes untouched


# --------------------------------------------------------------------------- telemetry
def test_telemetry_restarts_on_ramp_and_handover():
    t = PolTelemetry(3, 10, settle_frames=2)
    one = np.ones(3)
    for k in range(12):
        t.push(np.full(3, k), one, False)
    assert t.full and t.series()[-1, 0] == 11 and t.series()[0, 0] == 2
    assert t.push(np.zeros(3), np.array([0.5, 1, 1]), False)       # a ramp restarts it
    assert t.count == 0
    for k in range(5):
        t.push(np.full(3, k), one, False)
    assert t.count == 3                                            # 2 settling frames skipped
    assert t.push(np.zeros(3), one, True) and t.count == 0          # B-WFS hand-over restarts it


# --------------------------------------------------------------------------- predictor
@pytest.mark.parametrize("d", [1, 2, 3])
def test_predictor_weights_of_a_sinusoid(d):
    # x_{t+d} = sin(w(d+1))/sin(w) x_t - sin(w d)/sin(w) x_{t-1} exactly, for any sinusoid.
    w = 2 * np.pi * 23.0 / 2000.0
    x = np.sin(w * np.arange(600) + 0.3)[:, None]
    wts = pr.fit_predictor(x, 2, d, regularisation=0.0)
    np.testing.assert_allclose(wts[:, 0], [np.sin(w * (d + 1)) / np.sin(w), -np.sin(w * d) / np.sin(w)], rtol=1e-6)


def test_prediction_beats_integrator_frozen_flow():
    # Frozen flow, one layer (10 m/s), no noise, delay 2, 2 kHz: the predictive
    # controller's residual is >= 2x below the integrator's (fixed 0.4 and optimized gains).
    rate, d, m = 2000.0, 2, 16
    n = 2400
    phi = frozen_flow_modes(m, n, rate, wind_mps=10.0, seed=4)
    start = n // 2
    ri = run_modal_loop(ModalIntegrator(m, d, 0.4, [], (0, 0)), phi).residual_var_m2(start).sum()
    ro = run_modal_loop(mg.OptimizedGainController(m, d, 0.4, [], (0, 0), rate_hz=rate), phi).residual_var_m2(start).sum()
    ctl = pr.PredictiveController(m, d, 0.4, [], (0, 0), rate_hz=rate)
    rp = run_modal_loop(ctl, phi).residual_var_m2(start).sum()
    # guard trips are rare here (measured: 1 mode once in 1.2 s, re-qualified at the next fit)
    assert ctl.predicted.all() and ctl.n_guard_trips <= 2
    assert np.sqrt(ri / rp) >= 2.0 and np.sqrt(ro / rp) >= 2.0, (np.sqrt([ri, ro, rp]) * 1e9)


def test_predictor_with_noise_not_worse_than_integrator():
    # Frozen flow + white noise of ~the turbulence's high-order level: the Wiener-type predictor
    # leaves no more than the integrator at its fixed gain (0.4, d = 2).
    rate, d, m, n = 2000.0, 2, 16, 2400
    phi = frozen_flow_modes(m, n, rate, wind_mps=10.0, seed=4)
    sig = 3e-9
    ri = run_modal_loop(ModalIntegrator(m, d, 0.4, [], (0, 0)), phi, sig, np.random.default_rng(0))
    rp = run_modal_loop(pr.PredictiveController(m, d, 0.4, [], (0, 0), rate_hz=rate), phi, sig,
                        np.random.default_rng(0))
    assert rp.residual_var_m2(n // 2).sum() <= ri.residual_var_m2(n // 2).sum()


def test_predictor_guard_falls_back():
    # Trained on a smooth signal, then the disturbance turns white: the extrapolating predictor
    # amplifies it, the guard hands the modes back, and the last quarter's residual is within
    # 20 % of the integrator's (or better, once re-fitted).
    rate, d, m, n = 2000.0, 2, 4, 2400
    t = np.arange(n) / rate
    smooth = 100e-9 * np.sin(2 * np.pi * 5.0 * t[:, None] + np.arange(m))
    white = 30e-9 * np.random.default_rng(1).standard_normal((n, m))
    phi = np.where(t[:, None] < 0.6, smooth, white)
    ctl = pr.PredictiveController(m, d, 0.4, [], (0, 0), rate_hz=rate, update_s=0.05)
    rp = run_modal_loop(ctl, phi)
    ri = run_modal_loop(ModalIntegrator(m, d, 0.4, [], (0, 0)), phi)
    assert ctl.n_guard_trips >= 1
    assert rp.residual_var_m2(3 * n // 4).sum() <= 1.2 * ri.residual_var_m2(3 * n // 4).sum()


def test_predictor_with_an_offloading_corrector():
    # A second corrector (an LODM) holds a step-wise part of the turbulence (half of it,
    # refreshed every 8 frames). Told the shape it will have when the command acts
    # (set_external_m(now, future)), the predictor predicts the turbulence and commands the
    # rest: within 30 % of the residual without that corrector. Told only the current shape, or
    # nothing, the steps are unpredictable jumps (measured 11.0 and 12.8 nm against 2.5 nm).
    rate, d, m, n = 2000.0, 2, 8, 2400
    phi = frozen_flow_modes(m, n, rate, wind_mps=10.0, seed=4)
    ext = 0.5 * phi[(np.arange(n) // 8) * 8]

    def run(**kw):
        c = pr.PredictiveController(m, d, 0.4, [], (0, 0), rate_hz=rate)
        return run_modal_loop(c, phi, **kw).residual_var_m2(n // 2).sum()

    r0 = run()
    r_told = run(external_m=ext)
    r_now = run(external_m=ext, tell_future=False)
    r_blind = run(external_m=ext, tell_external=False)
    assert r_told <= 1.3 ** 2 * r0 and r_told < r_now < r_blind, np.sqrt([r0, r_told, r_now, r_blind]) * 1e9


def test_predictor_reset_and_ramp():
    rate, m = 2000.0, 4
    phi = frozen_flow_modes(m, 800, rate, seed=1)
    ctl = pr.PredictiveController(m, 2, 0.4, [], (0, 0), rate_hz=rate)
    run_modal_loop(ctl, phi)
    assert ctl.predicted.any()
    ctl.step(np.zeros(m), np.full(m, 0.5), False)                 # a ramp frame: all back to the integrator
    assert not ctl.predicted.any()
    ctl.reset()
    assert np.all(ctl.applied_m() == 0) and np.all(ctl.state_m() == 0) and ctl.telemetry.count == 0


def test_same_seed_same_result():
    r = acc.modal_runner(n_modes=8, duration_s=0.3)
    for ov in ({"xao.controller": "predictive", "xao.gain_mode": "optimized"},
               {"xao.controller": "integrator", "xao.gain_mode": "optimized"}):
        acc.check_same_seed(r, {**acc.TURBULENT_NOISY, **ov, "seed": 3})
    a = r({**acc.TURBULENT_NOISY, "seed": 3})["wfe_nm"]
    b = r({**acc.TURBULENT_NOISY, "seed": 4})["wfe_nm"]
    assert a != b


def test_acceptance_checks_on_the_modal_bench():
    r = acc.modal_runner(n_modes=12, duration_s=0.5)
    assert acc.check_prediction_beats_integrator(r)["ratio"] >= 2.0
    acc.check_optimized_lowers_noise(r)
    acc.check_gain_falls_with_snr(r)


def test_predictor_refits_on_schedule_and_stays_finite():
    """1200 modes at 4 kHz, order 6, re-fit every 0.1 s: >= 4 fits in 0.5 s and a finite command.
    Its cost per frame against the paper R-WFS matvec is a benchmark: pipelines/bench_predictor.py."""
    m, rate, n = 1200, 4000.0, 2000
    rng = np.random.default_rng(0)
    meas = rng.standard_normal((n, m)) * 1e-9
    ones = np.ones(m)
    ctl = pr.PredictiveController(m, 1, 1.0, np.full(100, 0.5), (0, 100), rate_hz=rate)
    for k in range(n):
        ctl.step(meas[k], ones, True)
    assert ctl.n_fits >= 4
    assert np.all(np.isfinite(ctl.state_m()))


# --------------------------------------------------------------------------- config
def test_config_keys_and_dispatch():
    c = compose(["xao.gain_mode=optimized", "xao.controller=predictive", "fidelity=quick"])
    ctl = make_law(as_structured(c).xao, 50, (0, 10))
    assert isinstance(ctl, pr.PredictiveController) and ctl.gain_optimizer is not None
    assert type(make_law(as_structured(compose([])).xao, 50, (0, 10))) is ModalIntegrator
    assert isinstance(make_law(as_structured(compose(["xao.gain_mode=optimized"])).xao, 50, (0, 10)), mg.OptimizedGainController)
    with pytest.raises(ConfigError, match="xao.controller"):
        compose(["xao.controller=kalman"])
    with pytest.raises(ConfigError, match="xao.gain_margin"):
        compose(["xao.gain_margin=0.5"])
