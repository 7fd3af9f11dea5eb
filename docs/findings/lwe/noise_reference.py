import json, numpy as np
from ristretto_grid.config import compose
from ristretto_grid.simulate import simulate
for pm in (0, 3):
    v = []
    for seed in (1, 2, 3):
        ds = simulate(compose(["lwe=disabled", "condition=p50", "atmosphere.enabled=false", "xao.rate_hz=2000.0",
                               "xao.delay_frames=1", "xao.gain=1.0", "airmass=1.0", "duration_s=0.15",
                               "xao.t_switch_s=0.05", "xao.bootstrap_s=0.01", f"seed={seed}", f"xao.petal_modes={pm}"]))
        v.append(float(ds.rho_star_mean))
    a = np.array(v); print(json.dumps({"petal_modes": pm, "rho": v, "mean": a.mean(), "se": a.std(ddof=1) / 3 ** 0.5}), flush=True)
