"""Per-frame cost of the wavefront sensors on one core (``python3 -m ristretto_grid.wfs.bench``).

Every time is the minimum over repeats (the machine is shared). BLAS is limited to one
thread with ``threadpoolctl`` when it is installed, and the FFTs run with ``workers=1``.
"""
from __future__ import annotations

import sys
import time
import warnings

import numpy as np

from ..optics.pupil import make_pupil
from ..threads import one_blas_thread
from .detector import Detector
from .pyramid import PyramidWFS
from .zernike import ZernikeWFS


def _tmin(f, repeats):
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


def bench_wfs(n_px: int = 120, n_subap: int | None = None, repeats: int = 30) -> dict:
    """Times [ms] of image, image+signal and detector read for the R-WFS pyramid (3 sides,
    unmodulated; and 4 sides modulated 3 lambda/D, 16 steps) and the pi/8 Zernike B-WFS."""
    n_subap = n_subap or n_px // 2
    pupil = make_pupil(n_px)
    opd = np.random.default_rng(0).standard_normal(n_px * n_px) * 50e-9
    out = {}
    with one_blas_thread():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sensors = {
                "pyramid": PyramidWFS(pupil, n_subap=n_subap),
                "zernike": ZernikeWFS(pupil, n_subap=n_subap),
                "pyramid4_mod3": PyramidWFS(pupil, n_subap=n_subap, sides=4, modulation_lod=3.0,
                                            modulation_steps=16),
            }
        for name, wfs in sensors.items():
            wfs.image(opd)
            out[f"{name}_image_ms"] = _tmin(lambda: wfs.image(opd), repeats)
            out[f"{name}_image_signal_ms"] = _tmin(lambda: wfs.signal(wfs.image(opd)), repeats)
            img = wfs.image(opd)
            for tag, pix in (("full", None), ("valid", wfs.valid_index)):
                det = Detector(4.1e5, 1 / 4000, rng=np.random.default_rng(1), pixels=pix)
                out[f"{name}_detector_{tag}_ms"] = _tmin(lambda: det.read(img), repeats)
    return out


if __name__ == "__main__":  # pragma: no cover
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 120
    for k, v in bench_wfs(n).items():
        print(f"{k:40s} {v:8.3f}")
