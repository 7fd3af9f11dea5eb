"""Each sensor's petal response: the petal-mode estimate against an injected quadrant-0 piston step,
on a flat wavefront and on a median (p50) closed-loop residual, for the four B-WFS types (Zernike
pi/10, pi/8, pi/2, unmodulated 3-sided pyramid) and the R-WFS. Writes petal_response.png / .json and
prints the table of docs/findings/lwe.md (slope at 50 nm, largest reading, first sign reversal).
Usage: PYTHONPATH=. python3 docs/findings/lwe/petal_response.py OUT_DIR"""
import json, math, sys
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
BASE = ["xao.petal_modes=3", "condition=p50", "duration_s=0.06", "xao.t_switch_s=0.03", "xao.bootstrap_s=0.01"]
spec = resolve(compose(BASE))
inst = Instrument.build(spec)
loop = Loop.from_config(inst, spec)
loop.run()
res = loop.last_residual_m                                   # (rows, N) closed-loop residual, p50
step = petal_basis(inst.pupil, (0,), ("piston",))[0].astype(np.float32)
n_kl = inst.n_modes - 3
proj = inst.projection.coefficients(step)[n_kl:].astype(float)
j = int(np.argmax(np.abs(proj)))                             # the petal mode the step loads most
amps = np.linspace(-1000e-9, 1000e-9, 81)
SENSORS = [("B-WFS Zernike pi/10", ["xao.bwfs.type=zernike", f"xao.bwfs.phase_shift_rad={math.pi / 10}"]),
           ("B-WFS Zernike pi/8", ["xao.bwfs.type=zernike", f"xao.bwfs.phase_shift_rad={math.pi / 8}"]),
           ("B-WFS Zernike pi/2", ["xao.bwfs.type=zernike", f"xao.bwfs.phase_shift_rad={math.pi / 2}"]),
           ("B-WFS pyramid", ["xao.bwfs.type=pyramid"]),
           ("R-WFS pyramid", None)]
data = {"amplitudes_nm": (amps * 1e9).tolist(), "projection": float(proj[j])}
fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), layout="constrained", sharey=True)
rows_out = []
for k, (name, over) in enumerate(SENSORS):
    if over is None:
        ch = inst.rwfs
    else:
        ch = Instrument.build(resolve(compose(BASE + over))).bwfs
    row = ch.row
    rws = list(range(ch.n_modes))[-3:]                      # the petal rows of this reconstructor
    for ax, (label, base) in zip(axes, (("flat", np.zeros_like(step)), ("p50 residual", res[row]))):
        s0 = ch.reconstructor @ ch.sensor.measure(base.astype(np.float32))
        est = np.array([float((ch.reconstructor @ ch.sensor.measure((base + a * step).astype(np.float32)) - s0)[rws[j]])
                        for a in amps]) / proj[j]
        data[f"{name} {label}"] = (est * 1e9).tolist()
        ax.plot(amps * 1e9, est * 1e9, "-" if over is not None else "--", color=f"C{k}", label=name)
        i50 = int(np.argmin(np.abs(amps - 50e-9)))
        pos = amps > 0
        imax = int(np.argmax(np.where(pos, est, -np.inf)))
        rev = [a for a, e in zip(amps[pos], est[pos]) if e < 0]
        rows_out.append((name, label, est[i50] / amps[i50], est[imax] * 1e9, amps[imax] * 1e9,
                         rev[0] * 1e9 if rev else float("nan")))
for ax, label in zip(axes, ("flat wavefront", "p50 closed-loop residual")):
    ax.plot(amps * 1e9, amps * 1e9, ":", color="k", lw=0.8, label="ideal")
    ax.set_title(label, fontsize=9)
    ax.set_xlabel("injected piston on quadrant 0 [nm OPD]")
    ax.grid(alpha=0.3)
axes[0].set_ylabel(f"petal mode {j + 1} estimate / projection [nm]")
axes[0].legend(fontsize=7)
fig.suptitle("Petal response of each sensor (its reconstructor's petal-mode estimate)", fontsize=10)
fig.savefig(out / "petal_response.png", dpi=110)
(out / "petal_response.json").write_text(json.dumps(data))
print("| sensor | wavefront | slope at 50 nm | largest reading [nm] (at step [nm]) | first sign reversal beyond [nm] |")
print("|---|---|---|---|---|")
for r in rows_out:
    print(f"| {r[0]} | {r[1]} | {r[2]:.3f} | {r[3]:.0f} ({r[4]:.0f}) | {'not within 1000' if math.isnan(r[5]) else f'{r[5]:.0f}'} |")
