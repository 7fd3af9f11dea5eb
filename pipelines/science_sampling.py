#!/usr/bin/env python3
"""The sampling error of ``fidelity.science_sample_s``: one run with every frame's couplings.

    python3 pipelines/science_sampling.py [DURATION_S] [overrides ...]
    e.g. python3 pipelines/science_sampling.py 1.0 fidelity=paper condition=p50 airmass=1.25

Runs the loop once with the science outputs on every frame (``fidelity.science_sample_s=0``),
records the instantaneous star coupling of every averaged frame (outer-fiber mean, per science
wavelength), and prints, for a sampling of one frame in d (d = 2, 4, 8): the d means of the d
sampling phases relative to the all-frames mean (their RMS spread is the sampling error over
this run's averaging window), the same scaled to the default 5 s run (1 / sqrt(frames)), the
standard error of the all-frames mean by batch means (blocks of 1, 10, 100 and 400 frames) and
the share of the series' power per band of frequency (f / frame rate). The loop does not depend
on the science sampling, so the one run gives every d exactly.
"""
from __future__ import annotations

import sys

import numpy as np

from ristretto_grid.config import as_structured, compose
from ristretto_grid.control.accumulators import CouplingAccumulator
from ristretto_grid.control.loop import Loop
from ristretto_grid.instrument import Instrument
from ristretto_grid.threads import one_blas_thread


def record_couplings(duration_s: float, overrides: list) -> tuple:
    """Frame indices and instantaneous outer-fiber star couplings (n_frames, n_wavelengths):
    a loop observer couples every averaged frame with its own :class:`CouplingAccumulator`."""
    cfg = as_structured(compose(list(overrides) + ["fidelity.science_sample_s=0"]))
    rows = []
    with one_blas_thread():
        inst = Instrument.build(cfg)
        loop = Loop.from_config(inst, cfg, duration_s)
        one = CouplingAccumulator(inst, 1)

        def observe(f) -> None:
            s0 = one.star.copy()
            one.add(f)
            if f.averaging:
                rows.append((f.k, (one.star - s0)[1:].mean(axis=0)))

        loop.observers.append(observe)
        loop.run()
    return np.array([k for k, _ in rows]), np.array([v for _, v in rows]), float(cfg.xao.rate_hz)


def main(argv: list) -> int:
    dur = float(argv[0]) if argv and "=" not in argv[0] else 1.0
    overrides = argv[1:] if argv and "=" not in argv[0] else argv
    k, star, rate = record_couplings(dur, overrides)
    x = star.mean(axis=1)
    m = x.mean()
    n5 = 0.9 * 5.0 * rate                        # averaged frames of a 5 s run (about)
    print(f"{len(x)} averaged frames at {rate:g} Hz; star coupling (outer fibers, band mean) {m:.4e}")
    for d in (2, 4, 8):
        est = np.array([x[k % d == ph].mean() for ph in range(d)]) / m - 1
        rms = float(np.sqrt(np.mean(est ** 2)))
        print(f"  1 frame in {d}: phases {np.array2string(est, precision=4)}; spread {100 * rms:.2f} % "
              f"(~{100 * rms * np.sqrt(len(x) / n5):.2f} % for a 5 s run)")

    def batch_se(b: int) -> float:
        nb = len(x) // b
        bm = x[: nb * b].reshape(nb, b).mean(axis=1)
        return float(bm.std(ddof=1) / np.sqrt(nb) / m)

    print("  standard error of the all-frames mean (batch means, relative): "
          + ", ".join(f"{b}: {100 * batch_se(b):.2f} %" for b in (1, 10, 100, 400) if len(x) // b >= 3))
    p = np.abs(np.fft.rfft(x - m)) ** 2
    f = np.fft.rfftfreq(len(x))
    bands = ((0, .02), (.02, .1), (.1, .2), (.2, .3), (.3, .4), (.4, .51))
    print("  power share per band of f / frame rate: "
          + ", ".join(f"[{lo:g}, {min(hi, .5):g}) {p[(f >= lo) & (f < hi)].sum() / p[1:].sum():.2f}" for lo, hi in bands))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
