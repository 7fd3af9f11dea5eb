"""``ristretto-grid bench``: milliseconds per closed-loop frame and its breakdown.

Times the real loop (the same code path as ``simulate``) at steady state with every part
active from the first frame: both WFS (the B-WFS switch forced to t = 0), the 7 wavelengths,
PIAAN couplings every frame. BLAS and FFTs are limited to one thread (one core). The
instrument is built (or loaded from the disk cache) first; ``calibration_s`` reports the
compute time of the calibration artefacts (KL basis + the R-WFS and B-WFS interaction
matrices and reconstructors) as recorded when they were built, ``bootstrap_calibration_s``
that of the modulated bootstrap sensor's matrix (an extra of the loop, control/loop.py),
``calibration_parts_s`` each part, and ``instrument_load_s`` the wall time of this build/load.
"""
from __future__ import annotations

import platform
import time
from typing import Any, Dict, List, Optional


def run_bench(overrides: Optional[List[str]] = None, n_frames: int = 200, warmup: int = 20) -> Dict[str, Any]:
    from .config import as_structured, compose
    from .control.loop import FrameTimer, Loop
    from .instrument import Instrument
    from .simulate import _threads_one

    cfg_dc = compose(list(overrides or []))
    cfg = as_structured(cfg_dc)
    cfg.xao.t_switch_s = 0.0
    with _threads_one():
        t0 = time.perf_counter()
        inst = Instrument.build(cfg)
        load_s = time.perf_counter() - t0
        total = n_frames + warmup
        dur = total / cfg.xao.rate_hz
        warm_timer = FrameTimer()
        loop = Loop(inst, cfg, dur, timer=warm_timer, bench=True)
        timer = FrameTimer()

        def switch(done: int, _total: int) -> None:
            if done == warmup:
                loop.timer = timer
                state["t"] = time.perf_counter()

        state: Dict[str, float] = {}
        loop.run(progress=switch)
        elapsed = time.perf_counter() - state["t"]
    breakdown = {k: round(v, 4) for k, v in timer.breakdown_ms().items()}
    return {
        "ms_per_frame": round(1e3 * elapsed / n_frames, 4),
        "breakdown_ms": breakdown,
        "calibration_s": round(inst.calibration_s, 3),
        "bootstrap_calibration_s": round(inst.calibration_parts_s.get("bootstrap", 0.0), 3),
        "calibration_parts_s": {k: round(v, 3) for k, v in inst.calibration_parts_s.items()},
        "instrument_load_s": round(load_s, 3),
        "fidelity": cfg.fidelity.name,
        "pupil_px": cfg.fidelity.pupil_px,
        "n_modes": inst.n_modes,
        "n_wavelengths": len(inst.wavelengths_m),
        "frames": n_frames,
        "rate_hz": cfg.xao.rate_hz,
        "threads": 1,
        "machine": platform.processor() or platform.machine(),
    }


def format_bench(r: Dict[str, Any]) -> str:
    lines = [f"fidelity={r['fidelity']} ({r['pupil_px']} px, {r['n_modes']} modes, {r['n_wavelengths']} wavelengths), "
             f"{r['frames']} frames on 1 thread",
             f"  ms_per_frame   {r['ms_per_frame']:.3f}"]
    for k, v in sorted(r["breakdown_ms"].items(), key=lambda kv: -kv[1]):
        lines.append(f"    {k:<14s} {v:.3f} ms")
    lines.append(f"  calibration_s  {r['calibration_s']:.1f} s: KL + R-WFS + B-WFS (compute time when built; "
                 f"load now {r['instrument_load_s']:.1f} s)")
    parts = ", ".join(f"{k} {v:.1f}" for k, v in r.get("calibration_parts_s", {}).items())
    lines.append(f"    parts [s]: {parts}; the modulated bootstrap sensor's matrix is extra: "
                 f"{r.get('bootstrap_calibration_s', 0.0):.1f} s")
    return "\n".join(lines)
