"""ms per frame and its split: petal modes off/on x LWE (fitting floor) off/on, interleaved, in one process."""
import json, time, numpy as np
from ristretto_grid.config import compose, resolve
from ristretto_grid.instrument import Instrument
from ristretto_grid.control.loop import Loop, FrameTimer
BASE = ["condition=p50", "duration_s=0.06", "xao.t_switch_s=0.03", "xao.bootstrap_s=0.01"]
LWE = ["lwe=petal"]
V = {"main-equivalent": [], "petal3": ["xao.petal_modes=3"], "lwe(floor)": LWE, "petal3+lwe(floor)": ["xao.petal_modes=3"] + LWE}
res = {k: [] for k in V}
specs = {k: resolve(compose(BASE + v)) for k, v in V.items()}
insts = {k: Instrument.build(s, use_memo=False) for k, s in specs.items()}
import os
for r in range(int(os.environ.get("ROUNDS", "2"))):
    for k in V:
        T = FrameTimer()
        loop = Loop.from_config(insts[k], specs[k], timer=T)
        t = time.perf_counter(); loop.run(); w = time.perf_counter() - t
        d = {"ms": 1e3 * w / T.frames, **{p: round(v, 3) for p, v in T.breakdown_ms().items()},
             "lwe_floor_ms": 1e3 * T.details.get("lwe_floor", 0.0) / T.frames}
        res[k].append(d); print(k, json.dumps(d), flush=True)
for k, v in res.items():
    print("median", k, json.dumps({p: float(np.median([x[p] for x in v])) for p in v[0]}))
