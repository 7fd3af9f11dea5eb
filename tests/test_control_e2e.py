"""The control laws in the end-to-end loop against numbers from theory.

The same acceptance checks as tests/test_control_laws.py (tests/control_acceptance.py), run on the
real closed loop (``Loop`` of ``simulate``: atmosphere, DMs, the unmodulated pyramid with its
modulated bootstrap, optical gains, delay line) at quick fidelity, the B-WFS and the PIAAN
off where they are not the point (they cost time and the hand-over restarts the telemetry).

The residuals are measured from ``LATE_S`` to the end of the run (``control_acceptance.LateResidual``):
the adaptive laws make their first update ~0.16 s into a run (bootstrap 0.03 s + gain ramp +
``control_settle_s`` 0.02 s + a 0.1 s telemetry window), after the record's averaging start.
"Residual in the controlled modes" is the sum over the 1000 KL modes of the residual's
variance (the part a controller acts on; the fitting error outside them, ~60 nm at p50, is the
same for every controller).

Run time (2-core machine with a sweep on both cores): 75-110 s for the file, 15 loop runs.
"""
from __future__ import annotations

import numpy as np
import pytest

import control_acceptance as acc

from ristretto_grid import servo
from ristretto_grid.config import compose
from ristretto_grid.simulate import simulate

BASE = ("fidelity=quick", "xao.bwfs.enabled=false", "piaan.enabled=false")
LATE_S = 0.2


@pytest.fixture(scope="module")
def runs():
    """Memoised runners: the same overrides run once per module."""
    memo = {}

    def get(late_metric="controlled", base=BASE, late_from_s=LATE_S):
        r = acc.e2e_runner(base, late_from_s=late_from_s, late_metric=late_metric)

        def run(ov):
            key = (late_metric, tuple(base), late_from_s, tuple(sorted((k, str(v)) for k, v in ov.items())))
            if key not in memo:
                memo[key] = r(ov)
            return memo[key]

        return run

    return get


# --------------------------------------------------------------------------- (a) prediction
FROZEN = {**acc.FROZEN_FLOW, "duration_s": 0.3}


def test_prediction_halves_the_servo_lag_residual_e2e(runs):
    """Frozen flow, one layer (10 m/s), no noise, delay 2, 2 kHz, gain 0.4, ideal sensor
    (``ablation.ideal_sensor``: the modal projection of the residual, so the only error in the
    controlled modes is the servo lag, the case of the theory): the predictive controller leaves
    <= 0.5 x the integrator's residual in the controlled modes. Measured 2.89 nm against 12.32
    nm (0.23 x); every mode on the predictor at the end, 2 guard trips."""
    run = runs("controlled")
    out = acc.check_prediction_beats_integrator(run, 2.0, {**FROZEN, "ablation.ideal_sensor": True})
    rp = run({**FROZEN, "ablation.ideal_sensor": True, "xao.controller": "predictive", "xao.gain_mode": "fixed"})
    ctl = rp["controller"]
    print("\n(a) ideal sensor:", out, "fits", ctl.n_fits, "predicted", ctl.predicted.mean(), "trips", ctl.n_guard_trips)
    assert ctl.n_fits >= 2 and ctl.predicted.mean() > 0.95, (ctl.n_fits, ctl.predicted.mean())
    assert out["ratio"] >= 2.0


def _pyramid_runs(runs):
    run = runs("controlled")
    ri = run({**FROZEN, "xao.controller": "integrator", "xao.gain_mode": "fixed"})
    rp = run({**FROZEN, "xao.controller": "predictive", "xao.gain_mode": "fixed"})
    floor = run({**FROZEN, "ablation.lag_free": True, "xao.gain": 1.0, "xao.delay_frames": 1})
    assert ri["status"] == rp["status"] == floor["status"] == "ok"
    return ri["wfe_nm"], rp["wfe_nm"], floor["wfe_nm"]


def test_prediction_with_the_pyramid_beats_the_integrator(runs):
    """The same frozen flow sensed by the unmodulated pyramid: the predictor beats the
    integrator (measured 16.41 nm against 19.51 nm in the controlled modes), but not by 2x
    (next test). The residual in the controlled modes has a floor from the sensor's own
    measurement error (aliasing of the ~60 nm fitting residual into the controlled modes, and
    the non-linearity), which a controller that follows its sensor cannot remove: the lag-free
    loop at gain 1 (``ablation.lag_free``) leaves 14.73 nm. Over that floor the integrator
    leaves sqrt(19.51^2 - 14.73^2) = 12.8 nm (the ideal sensor's servo lag: 12.3 nm), the
    predictor 7.2 nm (ideal sensor: 2.9 nm)."""
    wi, wp, wf = _pyramid_runs(runs)
    print(f"\n(a) pyramid: integrator {wi:.2f} nm, predictive {wp:.2f} nm, lag-free floor {wf:.2f} nm")
    assert wp < wi, {"integrator_nm": wi, "predictive_nm": wp, "lag_free_floor_nm": wf}


@pytest.mark.xfail(strict=True, reason="with the pyramid the controlled-mode residual "
                   "is floored by the sensor's aliasing (previous test); the 2x of the theory holds "
                   "with the ideal sensor only")
def test_prediction_with_the_pyramid_halves_the_residual(runs):
    wi, wp, wf = _pyramid_runs(runs)
    assert wi / wp >= 2.0, {"integrator_nm": wi, "predictive_nm": wp, "lag_free_floor_nm": wf}


# --------------------------------------------------------------------------- (b) noise
STATIC = {**acc.STATIC_NOISY, "duration_s": 0.3}


def test_optimized_gains_lower_the_static_noise_residual_e2e(runs):
    """Static flat wavefront, photon noise, delay 1, 4 kHz. Theory at gain 1: each mode's noise
    residual is its measurement-noise variance times the noise gain g / (2 - g) = 1, so the
    residual in the controlled modes is sqrt(sum sigma_i^2) with sigma_i^2 the per-frame noise
    of the POL (no turbulence: the POL is the noise), to 10 %. Measured 29.09 nm against 28.80.
    Optimized gains (the optimum on pure noise is g -> 0): median < 0.05 (measured 0.0066, max
    0.079) and the residual below gain 1's (measured 9.42 nm, 0.32 x, over 0.2-0.3 s while the
    state left by gain 1 decays at the new gains)."""
    run = runs("controlled")
    out = acc.check_optimized_lowers_noise(run, STATIC)
    ro = run({**STATIC, "xao.controller": "integrator", "xao.gain": 1.0, "xao.gain_mode": "optimized"})
    rf = run({**STATIC, "xao.controller": "integrator", "xao.gain": 1.0, "xao.gain_mode": "fixed"})
    opt = ro["controller"].optimizer
    assert opt.n_updates >= 1
    pol = opt.telemetry.series()
    noise = np.var(pol, axis=0).sum() * 1e18 * servo.noise_gain(1.0, 1)
    print(f"\n(b) static: {out}, fixed {rf['wfe_nm']:.2f} nm vs theory {np.sqrt(noise):.2f} nm, "
          f"max optimized gain {ro['gains'].max():.4f}")
    assert rf["wfe_nm"] == pytest.approx(np.sqrt(noise), rel=0.1), (rf["wfe_nm"], np.sqrt(noise))
    assert out["median_gain"] < 0.05, out


TURB = {**acc.TURBULENT_NOISY, "duration_s": 0.25}


def test_optimized_gain_falls_with_the_snr_e2e(runs):
    """Turbulence (p50) and photon noise, delay 1, 4 kHz: dividing the R-WFS flux by 10 lowers
    the optimized gains (median over the modes; measured 0.234 -> 0.078; max 0.75), never
    above the bound g_max(1) / 2 = 1; within a run the gain falls from the low-order modes
    (high SNR: the turbulence falls with the mode order, the noise does not) to the high ones
    (measured median 0.436 on modes 1-10, 0.217 on modes 301-1000; 0.146 on modes 1-10 before
    the loop gave the optimizer the LODM's shape, control/telemetry.py LodmModalShape). (The
    check's default 100x fainter flux makes the loop lose lock at gain 1 before the first
    update: diverged at 0.07 s.)"""
    run = runs("controlled")
    out = acc.check_gain_falls_with_snr(run, 0.1, TURB)
    rb = run({**TURB, "xao.controller": "integrator", "xao.gain_mode": "optimized",
              "xao.rwfs.detector.flux_photons_per_ms": 4.1e5})
    g = rb["gains"]
    print(f"\n(b) SNR: {out}, median gain modes 1-10 {np.median(g[:10]):.3f}, 301-1000 {np.median(g[300:]):.3f}")
    assert np.median(g[:10]) > 1.5 * np.median(g[300:]), (np.median(g[:10]), np.median(g[300:]))
    assert out["median_gain_faint"] < out["median_gain_bright"]


# --------------------------------------------------------------------------- (c) stability
def test_optimized_gains_never_less_stable_e2e(runs):
    """The nightly grid's diverging case, gain 2.5 at 2 frames of delay (2 kHz; the integrator
    is stable below g_max(2) = 1): it still diverges at fixed gain; with gain_mode=optimized the
    gains start clipped to g_max(2) / 2 = 0.5 and the optimized ones stay below it, and the loop
    converges, as it does where the fixed gain (0.4) converges. The B-WFS is on (it takes its
    modes at 0.1 s, so both WFS's gains are optimised). Measured: fixed 2.5 diverged at
    0.08 s; the optimized gains end at <= 0.5 (the cap) on both WFS."""
    run = runs("controlled", base=("fidelity=quick", "piaan.enabled=false"), late_from_s=0.28)
    scen = {**acc.TURBULENT_NOISY, "duration_s": 0.3, "xao.rate_hz": 2000.0}
    base = {**scen, "xao.delay_frames": 2, "xao.controller": "integrator"}
    r = {f"{m}_{g}": run({**base, "xao.gain": g, "xao.gain_mode": m})
         for g in (0.4, 2.5) for m in ("fixed", "optimized")}
    st = {k: v["status"] for k, v in r.items()}
    print("\n(c)", {k: (v["status"], round(float(v["wfe_nm"]), 2), float(np.max(v["gains"]))) for k, v in r.items()},
          r["fixed_2.5"].get("reason"))
    assert st == {"fixed_0.4": "ok", "optimized_0.4": "ok", "fixed_2.5": "diverged", "optimized_2.5": "ok"}, st
    cap = servo.max_stable_gain(2) / 2.0
    for k in ("optimized_0.4", "optimized_2.5"):
        c = r[k]["controller"]
        assert c.optimizer.n_updates >= 1, k
        assert np.all(c.gains <= cap * (1 + 1e-9)) and np.all(c.gains_b <= cap * (1 + 1e-9)), k
        assert not np.allclose(c.gains_b, c.fixed_gains_b), k          # the B-WFS gains were optimised too
        # no worse than the fixed gain that converges (measured 28.45 and 28.13 nm against 31.04 nm)
        assert r[k]["wfe_nm"] < 1.1 * r["fixed_0.4"]["wfe_nm"], (k, r[k]["wfe_nm"], r["fixed_0.4"]["wfe_nm"])


# --------------------------------------------------------------------------- (d) reproducibility
def test_same_seed_same_record_e2e():
    """Predictive controller with optimized fall-back gains (both adaptive laws acting: first
    update at ~0.16 s of 0.2 s), the PIAAN on: the same seed gives a bit-identical record
    (every variable; wall times excepted), another seed another one."""
    ov = list(BASE[:2]) + ["piaan.decimation=4", "duration_s=0.2", "xao.controller=predictive",
                           "xao.gain_mode=optimized"]
    a = simulate(compose(ov + ["seed=3"]))
    b = simulate(compose(ov + ["seed=3"]))
    c = simulate(compose(ov + ["seed=4"]))
    assert str(a.status.values) == "ok", str(a.reason.values)
    timing = {"wall_s", "calibration_s", "ms_per_frame"}
    keep = [v for v in a.data_vars if v not in timing]
    for v in keep:
        assert a[v].identical(b[v]), v
    run_attrs = {"start_time", "end_time", "pid", "host", "breakdown_ms"}
    def same(ds):
        return {k: v for k, v in ds.attrs.items() if k not in run_attrs}

    assert same(a) == same(b)
    print(f"\n(d) seed 3: wfe {float(a.wfe_nm)!r} nm rho* {float(a.rho_star_mean)!r}; seed 4: {float(c.wfe_nm)!r} nm")
    assert not np.all(a.gain_rwfs.values == 1.0)                     # the optimized gains acted
    assert float(a.wfe_nm) != float(c.wfe_nm) and float(a.rho_star_mean) != float(c.rho_star_mean)
