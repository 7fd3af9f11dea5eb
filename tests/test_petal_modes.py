"""Petal modes in the control basis (``xao.petal_modes``): basis, calibration, sensing, identity,
quick fidelity, no turbulence, no noise."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import ConfigError, compose, resolve
from ristretto_grid.optics import lwe as L
from ristretto_grid.simulate import prepare_instrument, simulate

CALM = ["atmosphere.enabled=false", "noise.enabled=false", "dm.lodm_enabled=false", "duration_s=0.12",
        "xao.t_switch_s=0.05", "xao.bootstrap_s=0.01"]
PETAL = ["xao.petal_modes=3"]


@pytest.fixture(scope="module")
def inst():
    return prepare_instrument(compose(CALM + PETAL))


def test_default_keeps_the_run_and_instrument_identity():
    a, b = resolve(compose([])), resolve(compose(["xao.petal_modes=0", "xao.petal_sensor=bwfs"]))
    assert (a.run_id, a.instrument_id) == (b.run_id, b.instrument_id)
    c = resolve(compose(PETAL))
    assert c.instrument_id != a.instrument_id and c.run_id != a.run_id


@pytest.mark.parametrize("over", [["xao.petal_modes=2"], ["xao.petal_sensor=pyramid"],
                                  PETAL + ["xao.bwfs.enabled=false"]])
def test_bad_petal_settings_are_refused(over):
    with pytest.raises(ConfigError, match="petal"):
        compose(over)


def test_petal_modes_follow_the_kl_modes_and_the_bwfs_owns_them(inst):
    n = 1000
    assert inst.n_modes == n + 3 and inst.kl.petal_slice == slice(n, n + 3)
    assert inst.bwfs.extra_modes == (n, n + 1, n + 2) and inst.bwfs.n_modes == 103
    assert list(inst.bwfs.index[-4:]) == [99, n, n + 1, n + 2]
    assert inst.bwfs.reconstructor.shape[0] == 103 and inst.rwfs.reconstructor.shape[0] == n + 3
    w = inst.pupil_weights.astype(np.float64)
    M = inst.modes.astype(np.float64)
    cross = (M[n:] * w) @ M[:n].T                      # petal . KL: orthogonal (the KL complement)
    assert np.max(np.abs(cross)) < 1e-4
    assert np.allclose((M[n:] * w) @ M[n:].T, np.eye(3), atol=1e-4)
    rw = prepare_instrument(compose(CALM + PETAL + ["xao.petal_sensor=rwfs"]))
    assert rw.bwfs.extra_modes == () and rw.bwfs.n_modes == 100


def test_bwfs_measures_a_petal_piston_with_its_sign_and_scale(inst):
    """A 10 nm piston on quadrant 0 alone (the true step, not the HODM's fit), through the pi/8
    Zernike B-WFS and its reconstructor: each petal mode's estimate has the sign of the step's
    projection on it and is within 10 % of it (measured: 0.2 %); each DM-fitted petal mode injected
    alone is read as itself within 10 % (measured 0.995-0.997), cross-talk < 10 %."""
    ch = inst.bwfs
    a = 10e-9
    step = (L.petal_basis(inst.pupil, (0,), ("piston",))[0] * a).astype(np.float32)
    proj = inst.projection.coefficients(step)[1000:].astype(np.float64)
    meas = (ch.reconstructor @ ch.sensor.measure(step))[100:].astype(np.float64)
    big = np.abs(proj) > 0.05 * a
    assert big.sum() >= 2, proj
    assert np.all(np.sign(meas[big]) == np.sign(proj[big]))
    assert meas[big] == pytest.approx(proj[big], rel=0.1)
    for j in range(3):
        m = (ch.reconstructor @ ch.sensor.measure((a * inst.modes[1000 + j]).astype(np.float32)))[100:] / a
        assert m[j] == pytest.approx(1.0, rel=0.1)
        assert np.max(np.abs(np.delete(m, j))) < 0.1


def test_flat_wavefront_leak_is_unchanged_with_petal_modes():
    """No LWE, no turbulence: rho_star with the petal modes equals rho_star without (measured equal to
    the last digit; tolerance 1e-6 relative)."""
    a = simulate(compose(CALM))
    b = simulate(compose(CALM + PETAL))
    assert str(b.status.values) == "ok", str(b.reason.values)
    assert float(b.rho_star_mean) == pytest.approx(float(a.rho_star_mean), rel=1e-6)
    assert b.sizes["mode"] == 1003 and "lwe_fit_residual_nm" not in b


FROZEN_PETAL = ["lwe.enabled=true", "duration_s=0.2",
                "lwe.modes=[{kind:petal,amplitude_m:3e-7,correlation_hz:0.01,terms:[piston]}]"]


def test_closed_loop_on_a_frozen_petal_lwe_reaches_the_fitting_floor():
    """LWE alone (no turbulence, no noise): 300 nm RMS quadrant pistons, frozen over the run
    (Gauss-Markov at 0.01 Hz), 4 kHz, delay 1. With the petal modes rho_star <= 1.5 x its floor
    rho_star_lwe_fit (the target itself, no margin added) and the residual WFE <= 1.5 x the fit
    residual. A Gauss-Markov LWE at 2 Hz is farther from the floor for another reason, the
    integrator's lag on the process' f^-2 tail (docs/findings/lwe.md)."""
    ds = simulate(compose(CALM + PETAL + FROZEN_PETAL))
    assert str(ds.status.values) == "ok", str(ds.reason.values)
    floor = float(ds.rho_star_lwe_fit_mean)
    assert ds.rho_star_lwe_fit.shape == ds.rho_star.shape and np.isfinite(float(ds.lwe_fit_residual_nm))
    assert floor > 3 * 1.03e-5                        # the LWE's leak, not the PIAAN's own flat leak
    assert float(ds.rho_star_mean) <= 1.5 * floor, (float(ds.rho_star_mean), floor)
    assert float(ds.wfe_nm) <= 1.5 * float(ds.lwe_fit_residual_nm)


SMOOTH_PETAL = ["lwe.enabled=true", "duration_s=0.2", "lwe.temporal_order=2",
                "lwe.modes=[{kind:petal,amplitude_m:1.5e-7,correlation_hz:2.0,terms:[piston]}]"]


def test_closed_loop_on_a_smoothly_evolving_petal_lwe_reaches_the_fitting_floor():
    """LWE alone, quadrant pistons of 150 nm RMS (conf/lwe/petal.yaml's) evolving at 2 Hz with the
    second-order time model (PSD f^-4: the integrator's lag residual is 0.3 % of each coefficient's
    RMS, against 7 % for the first-order model), 4 kHz, delay 1, seed 1. With the petal modes rho_star
    <= 1.5 x its floor (the target, no margin; measured 1.09) and WFE <= 1.5 x the fit residual
    (measured 1.04). The first-order model at 2 Hz leaves the same run at 4.5 x its floor
    (docs/findings/lwe.md)."""
    ds = simulate(compose(CALM + PETAL + SMOOTH_PETAL))
    assert str(ds.status.values) == "ok" and int(ds.n_relocks) == 0, str(ds.reason.values)
    floor = float(ds.rho_star_lwe_fit_mean)
    assert floor > 1.5 * 1.03e-5                      # the LWE's leak, not the PIAAN's own flat leak
    assert float(ds.rho_star_mean) <= 1.5 * floor, (float(ds.rho_star_mean), floor)
    assert float(ds.wfe_nm) <= 1.5 * float(ds.lwe_fit_residual_nm)


def test_weighted_fusion_keeps_the_petal_modes_on_the_bwfs_and_the_floor():
    """With xao.fusion=weighted the KL modes of the B-WFS range are fused and the petal modes are
    read by the B-WFS alone (the pyramid's cross-talk across the spiders): the same frozen petal
    LWE reaches rho_star <= 1.5 x its floor (measured 1.20; split: 1.10)."""
    ds = simulate(compose(CALM + PETAL + FROZEN_PETAL + ["xao.fusion=weighted"]))
    assert str(ds.status.values) == "ok", str(ds.reason.values)
    assert float(ds.rho_star_mean) <= 1.5 * float(ds.rho_star_lwe_fit_mean)
