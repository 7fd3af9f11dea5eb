"""``ristretto-grid bench``: milliseconds per closed-loop frame and its breakdown.

Times the real run: the same :class:`~ristretto_grid.control.loop.Loop` and sequence as
``simulate`` (modulated bootstrap, hand-overs, optical-gain probes, statistics, PSF, PIAAN),
with no physics flag. The run lasts long enough for every part to be on (the B-WFS switched,
the long-exposure averages running), and the clock starts at that steady state: from
``t_converged_s`` (the B-WFS switch + 20 ms) to the end, ``frames`` frames at least. BLAS and
FFTs are limited to one thread (one core). The instrument is built (or loaded from the disk
cache) first; ``calibration_s`` reports the compute time of the calibration artefacts (KL
basis + the R-WFS and B-WFS interaction matrices and reconstructors) as recorded when they
were built, ``bootstrap_calibration_s`` that of the modulated bootstrap sensor's matrix,
``calibration_parts_s`` each part, and ``instrument_load_s`` the wall time of this build/load.
"""
from __future__ import annotations

import platform
import time
from typing import Any, Dict, List, Optional


def run_bench(overrides: Optional[List[str]] = None, n_frames: int = 200) -> Dict[str, Any]:
    from .config import as_structured, compose
    from .control.loop import FrameTimer, Loop
    from .control.sequence import averaging_start_s
    from .instrument import Instrument
    from .simulate import _threads_one

    cfg = as_structured(compose(list(overrides or [])))
    rate = float(cfg.xao.rate_hz)
    # steady state: averaging on (after the B-WFS switch); long enough that the averaging
    # start is not capped at half the run (control/sequence.py)
    t_steady = averaging_start_s(cfg, float("inf"))
    duration = max(2.0 * t_steady, t_steady + n_frames / rate)
    with _threads_one():
        t0 = time.perf_counter()
        inst = Instrument.build(cfg)
        load_s = time.perf_counter() - t0
        loop = Loop.from_config(inst, cfg, duration, timer=FrameTimer())
        k0 = loop.seq.timing.conv_frame
        timer = FrameTimer()
        state: Dict[str, Any] = {}

        def start_clock(done: int, _total: int) -> None:
            if done == k0:
                loop.timer = timer
                state["t"] = time.perf_counter()
                state["bwfs_on"] = loop.seq.b_on
                state["modulated"] = loop.seq.boot_end > k0

        out = loop.run(progress=start_clock)
        elapsed = time.perf_counter() - state["t"]
    timed = loop.n_frames - k0
    breakdown = {k: round(v, 4) for k, v in timer.breakdown_ms().items()}
    return {
        "ms_per_frame": round(1e3 * elapsed / timed, 4),
        "breakdown_ms": breakdown,
        "calibration_s": round(inst.calibration_s, 3),
        "bootstrap_calibration_s": round(inst.calibration_parts_s.get("bootstrap", 0.0), 3),
        "calibration_parts_s": {k: round(v, 3) for k, v in inst.calibration_parts_s.items()},
        "instrument_load_s": round(load_s, 3),
        "fidelity": cfg.fidelity.name,
        "pupil_px": cfg.fidelity.pupil_px,
        "n_modes": inst.n_modes,
        "n_wavelengths": len(inst.wavelengths_m),
        "frames": timed,
        "timed_from_s": round(k0 / rate, 4),
        "bwfs_on": bool(state["bwfs_on"]),
        "rwfs_modulated": bool(state["modulated"]),
        "run_ms_per_frame": round(float(out["ms_per_frame"]), 4),
        "rate_hz": rate,
        "threads": 1,
        "machine": platform.processor() or platform.machine(),
    }


def format_bench(r: Dict[str, Any]) -> str:
    lines = [f"fidelity={r['fidelity']} ({r['pupil_px']} px, {r['n_modes']} modes, {r['n_wavelengths']} wavelengths), "
             f"{r['frames']} frames from t={r['timed_from_s']:g} s (steady state: B-WFS "
             f"{'on' if r['bwfs_on'] else 'off'}) on 1 thread",
             f"  ms_per_frame   {r['ms_per_frame']:.3f}"]
    for k, v in sorted(r["breakdown_ms"].items(), key=lambda kv: -kv[1]):
        lines.append(f"    {k:<14s} {v:.3f} ms")
    lines.append(f"  calibration_s  {r['calibration_s']:.1f} s: KL + R-WFS + B-WFS (compute time when built; "
                 f"load now {r['instrument_load_s']:.1f} s)")
    parts = ", ".join(f"{k} {v:.1f}" for k, v in r.get("calibration_parts_s", {}).items())
    lines.append(f"    parts [s]: {parts}; the modulated bootstrap sensor's matrix is extra: "
                 f"{r.get('bootstrap_calibration_s', 0.0):.1f} s")
    return "\n".join(lines)
