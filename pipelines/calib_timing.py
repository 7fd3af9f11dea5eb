"""Time a calibration from an empty cache: ``Instrument.build`` of ``fidelity=<name>`` in a
fresh temporary ``RISTRETTO_CACHE`` (removed afterwards). Prints one JSON line: build wall
[s], CPU of this process and of its forked calibration batches [s], the instrument's
``calibration_parts_s`` (KL, R-WFS, B-WFS, bootstrap; wall), then one line per cached matrix
(wall, CPU, processes). Compare two revisions in one window by alternating them, e.g.

    for v in /path/to/old /path/to/new; do (cd $v && PYTHONPATH=$v python3 pipelines/calib_timing.py paper); done
"""
import glob
import json
import os
import resource
import shutil
import sys
import tempfile
import time

fid = sys.argv[1] if len(sys.argv) > 1 else "quick"
os.environ["RISTRETTO_CACHE"] = tempfile.mkdtemp(prefix="calib-")
t0 = time.perf_counter()
import numpy as np  # noqa: E402

import ristretto_grid  # noqa: E402
from ristretto_grid.config import compose  # noqa: E402
from ristretto_grid.instrument import Instrument  # noqa: E402

cfg = compose([f"fidelity={fid}"])
t1 = time.perf_counter()
inst = Instrument.build(cfg, use_memo=False)
t2 = time.perf_counter()
ru, rc = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"code": os.path.dirname(os.path.dirname(ristretto_grid.__file__)), "fidelity": fid,
                  "build_wall_s": round(t2 - t1, 2), "import_s": round(t1 - t0, 2),
                  "cpu_self_s": round(ru.ru_utime + ru.ru_stime, 2),
                  "cpu_children_s": round(rc.ru_utime + rc.ru_stime, 2),
                  "parts_s": {k: round(v, 2) for k, v in inst.calibration_parts_s.items()},
                  "load1": round(os.getloadavg()[0], 1), "peak_rss_MB": ru.ru_maxrss // 1024}))
for f in sorted(glob.glob(os.path.join(os.environ["RISTRETTO_CACHE"], "calib-*.npz"))):
    with np.load(f) as a:
        print(json.dumps({os.path.basename(f).rsplit("-", 1)[0]:
                          {k: round(float(a[k]), 2) for k in ("calibration_s", "calibration_cpu_s", "calibration_jobs")
                           if k in a.files}}))
shutil.rmtree(os.environ["RISTRETTO_CACHE"])
