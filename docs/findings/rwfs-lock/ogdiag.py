"""One run with the R-WFS optical gains logged at every update, the hand-over gate's decisions,
the re-acquisitions and the residual (every 20th frame), for the loss-of-lock findings.

    PYTHONPATH=. python3 docs/findings/rwfs-lock/ogdiag.py OUT.json [overrides ...]

OUT.json holds the run's summary and ``log``: ``og`` rows (frame, modulated, mean optical gain
of all R-WFS modes, of modes 1-100, of the last 300), ``gate`` rows (frame, handed over),
``relock`` frames, ``res`` rows (frame, residual RMS at 1600 nm [rad]) and ``mod`` (the frames
where the R-WFS changes between the modulated and the unmodulated sensor). The wrappers only
read: the run is the one `simulate` gives.
"""
import json
import sys

import numpy as np

from ristretto_grid.config import compose
from ristretto_grid.control import optical_gain as ogm
from ristretto_grid.control import sequence as sq
from ristretto_grid.simulate import simulate, summary_dict

out, overrides = sys.argv[1], sys.argv[2:]
log = {"og": [], "relock": [], "gate": [], "res": [], "mod": []}
state = {"k": 0, "mod": None}

_update = ogm.OpticalGainTracker.update


def update(self, residual):
    og = _update(self, residual)
    if self.n_modes > 100:                       # the R-WFS tracker (the B-WFS has <= 100 modes)
        log["og"].append((state["k"], bool(state["mod"]), float(np.mean(og)), float(np.mean(og[:100])),
                          float(np.mean(og[-300:]))))
    return og


_plan = sq.AcquisitionSequencer.plan


def plan(self, k, rwfs_gate=None, bwfs_gate=None):
    state["k"] = k
    if rwfs_gate is not None and k == self.boot_end and self.timing.bootstrap_frames:
        gate = rwfs_gate

        def rwfs_gate():
            ok = gate()
            log["gate"].append((k, bool(ok)))
            return ok
    p = _plan(self, k, rwfs_gate, bwfs_gate)
    if p.modulated != state["mod"]:
        log["mod"].append((k, bool(p.modulated)))
        state["mod"] = p.modulated
    return p


_after = sq.AcquisitionSequencer.after_frame


def after_frame(self, k, residual_rad):
    event = _after(self, k, residual_rad)
    if k % 20 == 0:
        log["res"].append((k, float(residual_rad)))
    if event is sq.FrameEvent.RELOCK:
        log["relock"].append(k)
    return event


ogm.OpticalGainTracker.update = update
sq.AcquisitionSequencer.plan = plan
sq.AcquisitionSequencer.after_frame = after_frame

ds = simulate(compose(overrides))
summary = summary_dict(ds)
with open(out, "w") as f:
    json.dump({"summary": summary, "log": log}, f, default=str)
print(json.dumps({k: summary.get(k) for k in ("status", "n_relocks", "rwfs_modulated_fraction", "wfe_nm",
                                               "rho_star_mean")}, default=str))
