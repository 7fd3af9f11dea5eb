"""Each sensor's petal response: the petal-mode estimate against an injected quadrant-0 piston step,
on a flat wavefront and on a median (p50) closed-loop residual. Writes petal_response.png / .json.
Usage: PYTHONPATH=. python3 docs/findings/lwe/petal_response.py OUT_DIR"""
import json, sys
from pathlib import Path
import numpy as np
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt
from ristretto_grid.config import compose, resolve
from ristretto_grid.instrument import Instrument
from ristretto_grid.control.loop import Loop
from ristretto_grid.optics.lwe import petal_basis

out = Path(sys.argv[1]); out.mkdir(parents=True, exist_ok=True)
spec = resolve(compose(["xao.petal_modes=3", "condition=p50", "duration_s=0.06", "xao.t_switch_s=0.03",
                        "xao.bootstrap_s=0.01"]))
inst = Instrument.build(spec)
loop = Loop.from_config(inst, spec)
loop.run()
res = loop.last_residual_m                                   # (rows, N) closed-loop residual, p50
step = petal_basis(inst.pupil, (0,), ("piston",))[0].astype(np.float32)
n_kl = inst.n_modes - 3
proj = inst.projection.coefficients(step)[n_kl:].astype(float)
j = int(np.argmax(np.abs(proj)))                             # the petal mode the step loads most
amps = np.linspace(-800e-9, 800e-9, 33)
data = {"amplitudes_nm": (amps * 1e9).tolist(), "projection": float(proj[j])}
fig, ax = plt.subplots(figsize=(6, 4.2), layout="constrained")
for ch, col in ((inst.bwfs, "C0"), (inst.rwfs, "C3")):
    rows = list(range(ch.n_modes))[-3:]                     # the petal rows of this reconstructor
    for label, base, ls in (("flat", np.zeros_like(step), "-"), ("p50 residual", res[ch.row], "--")):
        s0 = ch.reconstructor @ ch.sensor.measure(base.astype(np.float32))
        est = [float((ch.reconstructor @ ch.sensor.measure((base + a * step).astype(np.float32)) - s0)[rows[j]])
               for a in amps]
        data[f"{ch.name} {label}"] = (np.array(est) / proj[j] * 1e9).tolist()
        ax.plot(amps * 1e9, np.array(est) / proj[j] * 1e9, ls, color=col,
                label=f"{ch.name} ({ch.sensor.__class__.__name__}), {label}")
ax.plot(amps * 1e9, amps * 1e9, ":", color="k", lw=0.8, label="ideal")
ax.set_xlabel("injected piston on quadrant 0 [nm OPD]")
ax.set_ylabel(f"petal mode {j + 1} estimate / projection [nm]")
ax.legend(fontsize=7)
ax.grid(alpha=0.3)
fig.savefig(out / "petal_response.png", dpi=110)
(out / "petal_response.json").write_text(json.dumps(data))
print("done", out)
