#!/usr/bin/env python3
"""Cost per frame of the predictive controller (1200 modes, 4 kHz, order 6, re-fits every 0.1 s
amortised) against a float32 matvec of 1200 x 5400 (the paper R-WFS reconstruction), timed in
the same process on one BLAS thread, so the ratio does not depend on the machine's speed.

    python3 pipelines/bench_predictor.py
"""
import time

import numpy as np
from threadpoolctl import threadpool_limits

from ristretto_grid.control import predictor as pr


def main() -> None:
    m, rate, n = 1200, 4000.0, 2000
    rng = np.random.default_rng(0)
    R = rng.standard_normal((m, 5400)).astype(np.float32)
    v = rng.standard_normal(5400).astype(np.float32)
    meas = rng.standard_normal((n, m)) * 1e-9
    ones = np.ones(m)
    with threadpool_limits(1):
        ref = []
        for _ in range(100):
            t0 = time.perf_counter()
            R @ v
            ref.append(time.perf_counter() - t0)
        ctl = pr.PredictiveController(m, 1, 1.0, np.full(100, 0.5), (0, 100), rate_hz=rate)
        dt = np.empty(n)
        for k in range(n):
            t0 = time.perf_counter()
            ctl.step(meas[k], ones, True)
            dt[k] = time.perf_counter() - t0
        for _ in range(100):
            t0 = time.perf_counter()
            R @ v
            ref.append(time.perf_counter() - t0)
    t_ref = float(np.median(ref))
    print(f"matvec 1200x5400 float32: {1e6 * t_ref:.1f} us (median)")
    print(f"predictor step: median {1e6 * np.median(dt):.1f} us = {np.median(dt) / t_ref:.3f} x matvec; "
          f"mean after 0.1 s (fits amortised) {1e6 * np.mean(dt[400:]):.1f} us = {np.mean(dt[400:]) / t_ref:.3f} x; "
          f"{ctl.n_fits} fits")


if __name__ == "__main__":
    main()
