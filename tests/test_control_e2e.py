"""Issue 12, item 4, in the end-to-end loop: the control laws against numbers from theory.

The same acceptance checks as tests/test_control_laws.py (control/acceptance.py), run on the
real closed loop (``Loop`` of ``simulate``: atmosphere, DMs, the unmodulated pyramid with its
modulated bootstrap, optical gains, delay line) at quick fidelity, the B-WFS and the PIAAN
off where they are not the point (they cost time and the hand-over restarts the telemetry).

The residuals are measured from ``LATE_S`` to the end of the run (``acceptance.LateResidual``):
the adaptive laws make their first update ~0.16 s into a run (bootstrap 0.03 s + gain ramp +
``control_settle_s`` 0.02 s + a 0.1 s telemetry window), after the record's averaging start.
"Residual in the controlled modes" is the sum over the 1000 KL modes of the residual's
variance (the part a controller acts on; the fitting error outside them, ~60 nm at p50, is the
same for every controller).

Run time (2-core machine with a sweep on both cores): ~2.5 min for the file, 14 loop runs.
"""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.control import acceptance as acc
from ristretto_grid.control import modal_gains as mg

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
    <= 0.5 x the integrator's residual in the controlled modes. Measured 2.9 nm against 12.3
    nm (0.24 x; modal bench 0.3-0.4 x); every mode on the predictor at the end, few guard trips."""
    run = runs("controlled")
    out = acc.check_prediction_beats_integrator(run, 2.0, {**FROZEN, "ablation.ideal_sensor": True})
    rp = run({**FROZEN, "ablation.ideal_sensor": True, "xao.controller": "predictive", "xao.gain_mode": "fixed"})
    ctl = rp["controller"]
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
    integrator (measured 19.2 nm against 22.6 nm in the controlled modes, LODM off), but not by
    2x (next test). The residual in the controlled modes has a floor from the sensor's own
    measurement error (aliasing of the ~60 nm fitting residual into the controlled modes, and
    the non-linearity), which a controller that follows its sensor cannot remove: the lag-free
    loop at gain 1 (``ablation.lag_free``) leaves 17.2 nm. Over that floor the integrator
    leaves sqrt(22.6^2 - 17.2^2) = 14.6 nm (the ideal sensor's servo lag: 13.6 nm), the
    predictor 8.5 nm (ideal sensor: 3.2 nm)."""
    wi, wp, wf = _pyramid_runs(runs)
    assert wp < wi, {"integrator_nm": wi, "predictive_nm": wp, "lag_free_floor_nm": wf}


@pytest.mark.xfail(strict=True, reason="issue 12 finding: with the pyramid the controlled-mode residual "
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
    of the POL (no turbulence: the POL is the noise), to 10 %. Measured 29.0 nm against 28.8.
    Optimized gains (the optimum on pure noise is g -> 0): median < 0.05 and the residual
    below gain 1's (measured 8.4 nm, 0.29 x, over 0.2-0.3 s while the state left by gain 1
    decays at the new gains)."""
    run = runs("controlled")
    out = acc.check_optimized_lowers_noise(run, STATIC)
    ro = run({**STATIC, "xao.controller": "integrator", "xao.gain": 1.0, "xao.gain_mode": "optimized"})
    rf = run({**STATIC, "xao.controller": "integrator", "xao.gain": 1.0, "xao.gain_mode": "fixed"})
    opt = ro["controller"].optimizer
    assert opt.n_updates >= 1
    pol = opt.telemetry.series()
    noise = np.var(pol, axis=0).sum() * 1e18 * mg.noise_gain(1.0, 1)
    assert rf["wfe_nm"] == pytest.approx(np.sqrt(noise), rel=0.1), (rf["wfe_nm"], np.sqrt(noise))
    assert out["median_gain"] < 0.05, out


TURB = {**acc.TURBULENT_NOISY, "duration_s": 0.25}


def test_optimized_gain_falls_with_the_snr_e2e(runs):
    """Turbulence (p50) and photon noise, delay 1, 4 kHz: dividing the R-WFS flux by 10 lowers
    the optimized gains (median over the modes; measured 0.23 -> 0.09), never above the bound
    g_max(1) / 2 = 1; within a run the gain falls from the low-order modes (high SNR: the
    turbulence falls with the mode order, the noise does not) to the high ones (measured median
    0.44 on modes 1-10, 0.22 on modes 301-1000). (The check's default 100x fainter flux makes
    the loop lose lock at gain 1 before the first update.)"""
    run = runs("controlled")
    out = acc.check_gain_falls_with_snr(run, 0.1, TURB)
    rb = run({**TURB, "xao.controller": "integrator", "xao.gain_mode": "optimized",
              "xao.rwfs.detector.flux_photons_per_ms": 4.1e5})
    g = rb["gains"]
    assert np.median(g[:10]) > 1.5 * np.median(g[300:]), (np.median(g[:10]), np.median(g[300:]))
    assert out["median_gain_faint"] < out["median_gain_bright"]


# --------------------------------------------------------------------------- (c) stability
def test_optimized_gains_never_less_stable_e2e(runs):
    """The nightly grid's diverging case, gain 2.5 at 2 frames of delay (2 kHz; the integrator
    is stable below g_max(2) = 1): it still diverges at fixed gain; with gain_mode=optimized the
    gains start clipped to g_max(2) / 2 = 0.5 and the optimized ones stay below it, and the loop
    converges, as it does where the fixed gain (0.4) converges. The B-WFS is on (it takes its
    modes at 0.1 s, so both WFS's gains are optimised)."""
    run = runs("controlled", base=("fidelity=quick", "piaan.enabled=false"), late_from_s=0.28)
    scen = {**acc.TURBULENT_NOISY, "duration_s": 0.3, "xao.rate_hz": 2000.0}
    base = {**scen, "xao.delay_frames": 2, "xao.controller": "integrator"}
    r = {f"{m}_{g}": run({**base, "xao.gain": g, "xao.gain_mode": m}) for g in (0.4, 2.5) for m in ("fixed", "optimized")}
    st = {k: v["status"] for k, v in r.items()}
    assert st == {"fixed_0.4": "ok", "optimized_0.4": "ok", "fixed_2.5": "diverged", "optimized_2.5": "ok"}, st
    cap = mg.max_stable_gain(2) / 2.0
    for k in ("optimized_0.4", "optimized_2.5"):
        c = r[k]["controller"]
        assert c.optimizer.n_updates >= 1, k
        assert np.all(c.gains <= cap * (1 + 1e-9)) and np.all(c.gains_b <= cap * (1 + 1e-9)), k
        assert not np.allclose(c.gains_b, c.fixed_gains_b), k          # the B-WFS gains were optimised too
        # no worse than the fixed gain that converges (measured 31.5 nm against 31.8 nm, without B-WFS)
        assert r[k]["wfe_nm"] < 1.1 * r["fixed_0.4"]["wfe_nm"], (k, r[k]["wfe_nm"], r["fixed_0.4"]["wfe_nm"])


# --------------------------------------------------------------------------- (d) reproducibility
def test_same_seed_same_record_e2e():
    """Predictive controller with optimized fall-back gains (both adaptive laws acting: first
    update at ~0.16 s of 0.2 s), the PIAAN on: the same seed gives a bit-identical record
    (every variable; wall times excepted), another seed another one."""
    from ristretto_grid.config import compose
    from ristretto_grid.simulate import simulate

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
    assert {k: v for k, v in a.attrs.items() if k not in run_attrs} == {k: v for k, v in b.attrs.items() if k not in run_attrs}
    assert not np.all(a.gain_rwfs.values == 1.0)                     # the optimized gains acted
    assert float(a.wfe_nm) != float(c.wfe_nm) and float(a.rho_star_mean) != float(c.rho_star_mean)
