"""The smooth LWE (the HODM's least-squares fit of the petal pistons, conf/lwe/smooth.yaml) costs the
loop nothing it cannot correct: in the low-wind condition its rho_star equals the no-LWE one within one
standard error (3 seeds, quick fidelity, short runs). The pattern evolves at the 2 Hz of
conf/lwe/smooth.yaml with the second-order time model (lwe.temporal_order=2, PSD f^-4), which the
integrator follows (measured: 1.820e-4 +- 0.463e-4 against 1.845e-4 +- 0.465e-4 without LWE; paired
difference -2.5e-6 +- 4.3e-6). With the first-order model at 2 Hz the integrator's lag on the
process' f^-2 tail adds its own residual and the check fails (4.1e-4 +- 0.9e-4 against
1.8e-4 +- 0.5e-4, measured; docs/findings/lwe.md)."""
from __future__ import annotations

import math

import numpy as np

from ristretto_grid.analysis.tables import mean_se
from ristretto_grid.config import compose
from ristretto_grid.simulate import simulate

RUN = ["condition=lowwind", "duration_s=0.12", "xao.t_switch_s=0.05", "xao.bootstrap_s=0.01",
       "dm.lodm_enabled=false", "xao.rate_hz=2000.0", "xao.delay_frames=1"]
SMOOTH_IN_TIME = ["lwe.temporal_order=2"]


def test_smooth_lwe_rho_star_equals_no_lwe_within_one_standard_error():
    rho = {}
    for lwe in ("disabled", "smooth"):
        vals = []
        for seed in (1, 2, 3):
            ds = simulate(compose(RUN + [f"lwe={lwe}", f"seed={seed}"] + (SMOOTH_IN_TIME if lwe == "smooth" else [])))
            assert str(ds.status.values) == "ok", str(ds.reason.values)
            vals.append(float(ds.rho_star_mean))
        rho[lwe] = vals
    (m0, se0, _), (m1, se1, _) = mean_se(rho["disabled"]), mean_se(rho["smooth"])
    se = math.hypot(se0, se1)
    assert np.isfinite(se) and se > 0
    assert abs(m1 - m0) <= se, (rho, se)
    # the same seeds share their turbulence: the paired difference is within its own standard error
    md, sed, _ = mean_se(list(np.subtract(rho["smooth"], rho["disabled"])))
    assert np.isfinite(sed) and sed > 0 and abs(md) <= sed, (rho, md, sed)
