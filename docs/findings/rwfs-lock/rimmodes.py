"""Where the KL modes of the paper instrument put their actuator commands: the fraction of each
mode's command energy on the actuators with < 50 % of their IF volume on the pupil, by mode range.

    PYTHONPATH=. python3 docs/findings/rwfs-lock/rimmodes.py [dm.hodm_min_illumination]

The argument defaults to 0.3, the earlier setting (the config default is 0.1).
"""
import sys
import numpy as np
from ristretto_grid.config import compose
from ristretto_grid.simulate import prepare_instrument

ill = sys.argv[1] if len(sys.argv) > 1 else "0.3"
inst = prepare_instrument(compose(["fidelity=paper", f"dm.hodm_min_illumination={ill}"]))
h = inst.hodm
n = h.pupil.n_px
w = np.asarray(h.pupil.transmission, float)
on = (h._gy64.T @ w.reshape(n, n) @ h._gx64).ravel() / (2 * np.pi * h.sigma_m ** 2 / h.pupil.pixel_m ** 2)
frac = on[h.active]
weak = frac < 0.5
m2c = np.asarray(inst.m2c, float)
e = m2c ** 2
share = e[weak].sum(0) / e.sum(0)
print(f"ill {ill}: {h.n_act} actuators, {weak.sum()} below 50 % ({weak.mean():.1%})")
for lo, hi in ((0, 100), (100, 500), (500, 800), (800, 1000), (1000, 1100), (1100, 1200)):
    print(f"  modes {lo + 1}-{hi}: command energy on the weak actuators {share[lo:hi].mean():.1%}, "
          f"peak |command| per unit RMS {np.abs(m2c[:, lo:hi]).max(0).mean():.2f}")
