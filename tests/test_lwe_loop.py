"""The low-wind effect and dead actuators inside the closed loop, quick fidelity,
no turbulence, no noise: what the disturbance costs and what the loop gives back."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import as_structured, compose, duration_s
from ristretto_grid.optics import vibration as V
from ristretto_grid.optics.disturbances import build_disturbances
from ristretto_grid.servo import Integrator
from ristretto_grid.simulate import prepare_instrument, simulate

PETAL_100NM_Q0 = "lwe.modes=[{kind:petal,amplitude_m:1e-7,static:true,quadrants:[0],terms:[piston]}]"
CALM = ["atmosphere.enabled=false", "noise.enabled=false", "dm.lodm_enabled=false", "duration_s=0.12",
        "xao.t_switch_s=0.05", "xao.bootstrap_s=0.01"]


def _rho(over):
    ds = simulate(compose(CALM + over))
    assert str(ds.status.values) == "ok", str(ds.reason.values)
    return float(ds.rho_star_mean), ds


@pytest.fixture(scope="module")
def flat():
    return _rho([])[0]


def test_petal_piston_leaks_open_loop_and_the_zernike_bwfs_brings_it_back(flat):
    """100 nm piston on one quadrant: open loop (gains 0) rho_star > 1e-3; closed loop with the
    pi/8 Zernike B-WFS on modes 1-100 it returns within 2x of the flat-wavefront leak."""
    open_loop, _ = _rho(["lwe.enabled=true", PETAL_100NM_Q0, "xao.gain=0", "xao.bwfs.gain=0"])
    assert open_loop > 1e-3, open_loop
    closed, ds = _rho(["lwe.enabled=true", PETAL_100NM_Q0])
    assert closed < 2 * flat, (closed, flat)
    assert np.isfinite(float(ds.t_bwfs_switch_s))


def test_smooth_pattern_is_corrected_by_the_hodm(flat):
    """The smooth pattern (the HODM's fit of the petal piston) lies in the DM's range: the loop
    removes it (residual within 2x of the flat leak; open loop it leaks > 10x)."""
    smooth = "lwe.modes=[{kind:smooth,amplitude_m:1e-7,static:true,quadrants:[0],terms:[piston]}]"
    open_loop, _ = _rho(["lwe.enabled=true", smooth, "xao.gain=0", "xao.bwfs.gain=0"])
    closed, ds = _rho(["lwe.enabled=true", smooth, "xao.bwfs.enabled=false"])
    assert open_loop > 10 * flat and closed < 2 * flat, (open_loop, closed, flat)


def test_dead_actuator_raises_the_residual_and_the_loop_stays_stable():
    turb = ["duration_s=0.06", "xao.t_switch_s=0.03", "noise.enabled=false", "piaan.decimation=4",
            "dm.lodm_enabled=false"]
    a = simulate(compose(turb))
    b = simulate(compose(turb + ["dm.dead_actuators=[850]"]))      # 2 m from the centre (41 x 41 HODM)
    assert str(b.status.values) == "ok", str(b.reason.values)
    assert int(b.n_dead_actuators) == 1 and b.attrs["dead_actuators"] == "[850]"
    assert float(b.wfe_nm) > float(a.wfe_nm)
    assert float(b.wfe_nm) < 1.5 * float(a.wfe_nm)                  # a local error, not a loss of lock


def test_vibration_closed_loop_tip_tilt_residual_is_rejection_times_psd():
    """Tip/tilt vibration through the end-to-end loop: no turbulence, no noise, one
    peak at 50 Hz (damping 0.3, 20 nm RMS on each of tip and tilt), 2 kHz, delay 2 frames, gain 0.4 on
    both sensors (the B-WFS takes modes 1-100 at 0.06 s). The tip/tilt residual (``mode_residual_var``
    of KL modes 1-2, divided by the fraction p of the Zernike tip/tilt they hold: 0.97 on this basis,
    the rest is in the coma-like KL modes 8, 9, ...) is

    * within 20 % of ``2 int_0^{f_s/2} |E(f)|^2 S(f) df`` (E: the integrator's rejection of
      fourier/terms.py at this rate, delay and gain; S: the peak's PSD). The realisation scatter of a
      1.92 s window on two axes is 5.5 % (1 sigma, ``sqrt(int S_e^2 df / (2 T)) / int S_e df``);
      measured 124.4 nm^2 against 121.5 nm^2, 1.024x (seed 1; seeds 2, 3: 0.940x, 1.005x);
    * within 3 % of the same modal integrator run on the very series the loop was given (the
      realisation, sampled on the frames of ``mode_residual_var``; measured 0.991x, seeds 2, 3:
      0.996x, 0.992x): the e2e loop is that integrator; the optical-gain compensation, the bootstrap,
      the hand-over to the B-WFS and the DM fit add under 1 %.
    Open loop: 800 nm^2 (20 nm per axis). ~15-20 s (4000 frames).
    """
    meas, theory, realisation, p, open_loop = _vibration_residuals(seed=1)
    assert meas == pytest.approx(theory, rel=0.2), (meas, theory)
    assert meas == pytest.approx(realisation, rel=0.03), (meas, realisation)
    assert theory < 0.5 * open_loop                                    # the loop does reject (|E|^2 < 1/2)


def _vibration_residuals(seed: int):
    """(measured tip/tilt residual, theory, same-realisation integrator, p, open-loop variance) [m^2]
    of the vibration test above."""
    rate, d, g = 2000.0, 2, 0.4
    f0, zeta, sigma = 50.0, 0.3, 20e-9
    cfg = compose(["atmosphere.enabled=false", "noise.enabled=false", "dm.lodm_enabled=false",
                   "piaan.enabled=false", "duration_s=2.0", f"seed={seed}", "xao.t_switch_s=0.06",
                   "xao.bootstrap_s=0.01",
                   f"xao.rate_hz={rate}", f"xao.delay_frames={d}", f"xao.gain={g}", f"xao.bwfs.gain={g}",
                   "vibration.enabled=true",
                   f"vibration.peaks=[{{frequency_hz:{f0},damping:{zeta},rms_m:{sigma},modes:[2,3]}}]"])
    ds = simulate(cfg)
    assert str(ds.status.values) == "ok", str(ds.reason.values)
    assert float(ds.t_bwfs_switch_s) == pytest.approx(0.06)
    inst = prepare_instrument(cfg)
    Z = V.zernike_modes(inst.pupil, [2, 3])
    b = np.array([inst.projection.coefficients(z.astype(np.float32)) for z in Z], dtype=np.float64)
    p = float(np.sum(b[:, :2] ** 2) / np.sum(b ** 2))                 # tip/tilt held by KL modes 1-2
    assert 0.9 < p < 1.0
    meas = float(ds.mode_residual_var.values[:2].sum()) * 1e-18 / p   # [m^2], tip + tilt

    ctrl = Integrator(rate_hz=rate, delay_frames=d, gain=g)
    f = np.linspace(0.0, rate / 2, 400001)[1:]
    theory = 2 * np.trapezoid(np.abs(ctrl.rejection(f)) ** 2 * V.peak_psd(f, f0, zeta, sigma), f)

    # the same integrator on the series the loop was given (its seeded stream, control/loop.py)
    sc = as_structured(cfg)
    rng = np.random.default_rng(np.random.SeedSequence(int(sc.seed), spawn_key=(7921,)))
    (vib,) = build_disturbances(sc.lwe, sc.vibration, sc.xao.rate_hz, inst.pupil, inst.hodm, duration_s(cfg), rng)
    n = int(round(2.0 * rate))
    x = vib.coefficients_m[:n]
    c = np.zeros((n + d, 2))
    e = np.zeros((n, 2))
    for k in range(n):                                                 # c_k acts on frame k
        e[k] = x[k] - c[k]
        c[k + 1] = c[k] + (g * e[k + 1 - d] if k + 1 - d >= 0 else 0.0)
    every = int(round(rate * 5e-3))                                    # the record's 5 ms projections
    ks = [k for k in range(int(round(float(ds.t_converged_s) * rate)), n) if k % every == 0]
    realisation = float(np.mean(np.sum(e[ks] ** 2, axis=1)))
    return meas, theory, realisation, p, 2 * sigma ** 2
