"""Floor ratio: closed loop on the LWE alone (no turbulence, no noise) vs the HODM fitting floor.
Usage: [FC=corner_hz] [ONLY=petal,cool0.2,...] [SEEDS=1,2,3] python3 floor_ratio.py AMPLITUDE_M DURATION_S OUT.jsonl
[OVERRIDE ...] (e.g. lwe.temporal_order=2)"""
import json, sys, time, numpy as np
from ristretto_grid.config import compose
from ristretto_grid.simulate import simulate
amp = float(sys.argv[1]) if len(sys.argv) > 1 else 300e-9
dur = sys.argv[2] if len(sys.argv) > 2 else "0.25"
import os; fc = float(os.environ.get("FC", "2.0"))
CALM = ["atmosphere.enabled=false", "noise.enabled=false", "dm.lodm_enabled=false", f"duration_s={dur}",
        "xao.t_switch_s=0.05", "xao.bootstrap_s=0.01"]
PAT = {
 "petal": [f"lwe.modes=[{{kind:petal,amplitude_m:{amp},correlation_hz:{fc},terms:[piston]}}]"],
 "petal_tt": [f"lwe.modes=[{{kind:petal,amplitude_m:{amp},correlation_hz:{fc},terms:[piston]}},{{kind:petal,amplitude_m:{amp/3},correlation_hz:{fc},terms:[tip,tilt]}}]"],
 "cool0.05": [f"lwe.modes=[{{kind:cooling,amplitude_m:{amp},correlation_hz:{fc}}}]", "lwe.cooling_width_m=0.05"],
 "cool0.2": [f"lwe.modes=[{{kind:cooling,amplitude_m:{amp},correlation_hz:{fc}}}]", "lwe.cooling_width_m=0.2"],
 "cool0.5": [f"lwe.modes=[{{kind:cooling,amplitude_m:{amp},correlation_hz:{fc}}}]", "lwe.cooling_width_m=0.5"],
}
out = open(sys.argv[3] if len(sys.argv) > 3 else "/work/tmp-i24/ratio.jsonl", "a")
extra = sys.argv[4:] 
for seed in [int(x) for x in os.environ.get("SEEDS", "1,2,3").split(",")]:
    for name, ov in [(k, v) for k, v in PAT.items() if k in os.environ.get("ONLY", ",".join(PAT)).split(",")]:
        for pm in (["xao.petal_modes=0"], ["xao.petal_modes=3"]):
            t = time.time()
            ds = simulate(compose(CALM + ["lwe.enabled=true", f"seed={seed}"] + ov + pm + extra))
            r = dict(fc=fc, name=name, amp=amp, seed=seed, petal=pm[0], extra=extra, status=str(ds.status.values),
                     rho=float(ds.rho_star_mean), floor=float(ds.get("rho_star_lwe_fit_mean", np.nan)),
                     wfe=float(ds.wfe_nm), fit_nm=float(ds.get("lwe_fit_residual_nm", np.nan)),
                     relocks=float(ds.get("n_relocks", np.nan)), reason=str(ds.reason.values), wall=time.time() - t)
            out.write(json.dumps(r) + "\n"); out.flush()
