"""The low-wind effect and dead actuators inside the closed loop (issue 13, item 5), quick fidelity,
no turbulence, no noise: what the disturbance costs and what the loop gives back."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import compose
from ristretto_grid.simulate import simulate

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
