"""``ristretto-grid bench`` timed in thread CPU time instead of wall time (a load-robust A/B).

    PYTHONPATH=<tree> python3 pipelines/bench_cpu.py [overrides ...]      (default fidelity=paper)

On a machine shared by many processes the wall-clock ms per frame drifts by 2x between runs
(the process waits for a core); the thread CPU time of the same frames does not include those
waits (it still includes cache misses and memory stalls). Runs ``bench.run_bench`` with the loop's
and the bench's clock replaced by ``time.thread_time``; prints one JSON line: ``cpu_ms_per_frame``
and the per-part ``breakdown_cpu_ms``. Interleave runs of two trees for an A/B.
"""
import json
import sys
import time
import types

import ristretto_grid.bench as B
import ristretto_grid.control.loop as L

shim = types.SimpleNamespace(perf_counter=time.thread_time)
B.time = shim
L.time = shim
args = sys.argv[1:] or ["fidelity=paper"]
r = B.run_bench(args)
print(json.dumps({"cpu_ms_per_frame": r["ms_per_frame"], "breakdown_cpu_ms": r["breakdown_ms"]}))
