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
With ``xao.gain_mode=optimized`` or ``xao.controller=predictive`` the clock starts after the
laws' first update and runs over at least one update period (:func:`adaptive_steady_state`;
``adaptive_updates`` counts the updates timed). Their per-frame work and their periodic
updates run inside ``Controller.step``, which the loop times in the ``control`` share
(with the LODM shape they read, control/telemetry.py).

Machine floor (``floor_ms``, measured in the same process, one thread): the frame's
irreducible operations on this machine at this sampling - the R-WFS pyramid's forward and
inverse 2-D FFTs of its focal-plane field (complex64, ``n_fft`` square), one read of the R-WFS
loop reconstructor's bytes, and the PIAAN coupling of a flat phase once per coupling sample
(every ``LoopSettings.coupling_every`` frames: a third of a coupling per frame at paper and
4 kHz, control/loop.py ``science_stride``). ``ms_per_frame / floor_ms``
(``floor_ratio``) is a speed figure that holds across machines and days, where ms do not.

``run_simulate_bench`` (``bench --run``) times a whole ``simulate`` of the config (default
duration) instead and splits its wall time: calibration load, the modulated bootstrap frames,
the optical-gain probes, statistics, PSF, the focal plane (PSFs and coronagraphic PSFs per
wavelength, and the residual's spatial PSD), the rest of the frames, the record assembly and
the Fourier model's per-term PSDs that simulate adds beside the residual's.
"""
from __future__ import annotations

import platform
import time
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import scipy.fft as sfft

from . import record
from .config import as_structured, compose, duration_s
from .control.loop import FrameTimer, Loop
from .control.sequence import averaging_start_s
from .instrument import Instrument
from .threads import one_blas_thread


def run_bench(overrides: Optional[List[str]] = None, n_frames: int = 200) -> Dict[str, Any]:
    cfg = as_structured(compose(list(overrides or [])))
    rate = float(cfg.xao.rate_hz)
    # steady state: averaging on (after the B-WFS switch); long enough that the averaging
    # start is not capped at half the run (control/sequence.py)
    t_steady = averaging_start_s(cfg.xao, float("inf"))
    t_clock, span = adaptive_steady_state(cfg, t_steady, n_frames / rate)
    duration = max(2.0 * t_steady, t_clock + span)
    with one_blas_thread():
        t0 = time.perf_counter()
        inst = Instrument.build(cfg)
        load_s = time.perf_counter() - t0
        loop = Loop.from_config(inst, cfg, duration, timer=FrameTimer())
        k0 = max(loop.seq.timing.conv_frame, int(round(t_clock * rate)))
        timer = FrameTimer()
        state: Dict[str, Any] = {}

        def start_clock(done: int, _total: int) -> None:
            if done == k0:
                loop.timer = timer
                state["t"] = time.perf_counter()
                state["bwfs_on"] = loop.seq.b_on
                state["modulated"] = loop.seq.boot_end > k0
                state["updates0"] = adaptive_updates(loop.ctrl)

        out = loop.run(progress=start_clock)
        elapsed = time.perf_counter() - state["t"]
        floor = machine_floor_ms(inst, loop.settings.coupling_every)
    timed = loop.n_frames - k0
    breakdown = {k: round(v, 4) for k, v in timer.breakdown_ms().items()}
    ms = 1e3 * elapsed / timed
    return {
        "ms_per_frame": round(ms, 4),
        "breakdown_ms": breakdown,
        "floor_ms": round(floor["floor_ms"], 4),
        "floor_parts_ms": {k: round(v, 4) for k, v in floor.items() if k != "floor_ms"},
        "floor_ratio": round(ms / floor["floor_ms"], 3),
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
        "control_law": f"{cfg.xao.controller}/{cfg.xao.gain_mode}",
        "adaptive_updates": {k: v - state["updates0"].get(k, 0) for k, v in adaptive_updates(loop.ctrl).items()},
    }


def adaptive_steady_state(cfg: Any, t_steady_s: float, span_s: float) -> Tuple[float, float]:
    """When to start the clock and for how long [s] so that the adaptive control laws are
    timed in their steady state: an optimized-gain or predictive controller trains on the
    telemetry recorded since the last hand-over (the B-WFS switch, else the end of the
    bootstrap ramp) after ``control_settle_s``, for a window; before its first update it costs
    less than after (the predictor's guard and prediction run only on fitted modes). The clock
    then starts after the first update (one frame after it) and runs for at least one whole
    update period, so the periodic updates (gain optimisation, predictor fit) are amortised
    as in a long run: one per period. The fixed integrator: ``(t_steady_s, span_s)`` unchanged.
    (A hand-over gate that postpones the B-WFS switch postpones the first update too: the
    record's ``adaptive_updates`` says how many updates the timed frames held.)"""
    x = cfg.xao
    windows, periods = [], []
    if x.gain_mode != "fixed":
        windows.append(float(x.gain_window_s))
        periods.append(float(x.gain_update_s))
    if x.controller != "integrator":
        windows.append(float(x.predictor_window_s))
        periods.append(float(x.predictor_update_s))
    if not windows:
        return t_steady_s, span_s
    rate = float(x.rate_hz)
    if x.bwfs.enabled:
        t_handover = float(x.t_switch_s)
    else:
        t_handover = (float(x.bootstrap_s) if x.rwfs.type == "pyramid" and x.rwfs.modulation_lod == 0 else 0.0) \
            + x.gain_ramp_frames / rate
    t_first = t_handover + float(x.control_settle_s) + max(windows) + 1.0 / rate
    return max(t_steady_s, t_first), max(span_s, max(periods) + 2.0 / rate)


def adaptive_updates(ctrl: Any) -> Dict[str, int]:
    """Update counters of the controller's adaptive laws (empty for the fixed integrator):
    ``gain_updates`` (optimized gains), ``predictor_fits``."""
    out: Dict[str, int] = {}
    opt = getattr(ctrl, "optimizer", None) or getattr(ctrl, "gain_optimizer", None)
    if opt is not None:
        out["gain_updates"] = int(opt.n_updates)
    if hasattr(ctrl, "n_fits"):
        out["predictor_fits"] = int(ctrl.n_fits)
    return out


def _best_ms(f, repeats: int = 7, number: int = 5) -> float:
    """Minimum over ``repeats`` of the mean time [ms] of ``number`` calls of ``f``."""
    f()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            f()
        best = min(best, (time.perf_counter() - t0) / number)
    return 1e3 * best


def machine_floor_ms(inst: Any, coupling_every: int = 1) -> Dict[str, float]:
    """The frame's irreducible operations on this machine, one thread [ms] (module docstring);
    the PIAAN coupling counts ``1 / coupling_every`` of a product per frame (the loop couples
    every ``LoopSettings.coupling_every`` frames)."""
    sensor = inst.rwfs.sensor
    n = int(getattr(sensor, "n_fft", 3 * inst.pupil.n_px))
    field = (np.random.default_rng(0).standard_normal((n, n)) + 0j).astype(np.complex64)
    fft_ms = _best_ms(lambda: sfft.ifft2(sfft.fft2(field, workers=1), workers=1))
    flat = inst.rwfs.loop_matrix.stored.reshape(-1)
    words = flat[: flat.size - flat.size % 4].view(np.int64)
    read_ms = _best_ms(lambda: np.bitwise_or.reduce(words))
    piaan_ms = 0.0
    if inst.ifu is not None:
        ph = np.zeros((inst.rows.n_science, inst.pupil.n_px ** 2), dtype=np.float32)
        piaan_ms = _best_ms(lambda: inst.ifu.couple(ph)) / max(1, int(coupling_every))
    return {"floor_ms": fft_ms + read_ms + piaan_ms, "pyramid_ffts": fft_ms, "reconstructor_read": read_ms,
            "piaan_coupling": piaan_ms}


def run_simulate_bench(overrides: Optional[List[str]] = None) -> Dict[str, Any]:
    """Time a whole ``simulate`` of ``overrides`` (its default duration) and split its wall time."""
    cfg_dc = compose(list(overrides or []))
    cfg = as_structured(cfg_dc)
    dur = duration_s(cfg_dc)
    with one_blas_thread():
        t0 = time.perf_counter()
        inst = Instrument.build(cfg)
        t1 = time.perf_counter()
        timer = FrameTimer()
        loop = Loop.from_config(inst, cfg, dur, timer=timer)
        t2 = time.perf_counter()
        out = loop.run()
        t3 = time.perf_counter()

        rec_t0 = time.perf_counter()         # what simulate adds after the loop: the record
        vals = {k: v for k, v in out.items() if not k.startswith("_")}
        record.make_record({**vals, "status": "ok", "reason": ""}, list(cfg.piaan.wavelengths_m),
                           coords={"time": out["_time"]})
        record_s = time.perf_counter() - rec_t0
        fourier_s = 0.0
        if "_psd_wavelength_m" in out:                # simulate's Fourier per-term PSDs beside the residual's
            from .fourier.model import term_psd_profiles   # local: the Fourier model is a heavier import (numba)
            t_f = time.perf_counter()
            term_psd_profiles(cfg, out["_psd_wavelength_m"])
            fourier_s = time.perf_counter() - t_f
        floor = machine_floor_ms(inst, loop.settings.coupling_every)
    n = loop.n_frames
    d = timer.details
    mod_s = d.get("modulated_frames", 0.0)
    loop_s = t3 - t2
    split = {"calibration_load": t1 - t0, "loop_setup": t2 - t1, "bootstrap_frames": mod_s,
             "optical_gain_probes": d.get("optical_gain_probes", 0.0), "statistics": d.get("statistics", 0.0),
             "psf": d.get("psf", 0.0), "focal_plane": d.get("focal_plane", 0.0), "record": record_s,
             "fourier_psd": fourier_s}
    if "telemetry" in d:                          # record.telemetry on
        split["telemetry"] = d["telemetry"]
    split["other_frames"] = (loop_s - mod_s - split["optical_gain_probes"] - split["statistics"] - split["psf"]
                             - split["focal_plane"] - split.get("telemetry", 0.0))
    ms = 1e3 * loop_s / n
    return {
        "mode": "run", "duration_s": dur, "frames": n, "ms_per_frame": round(ms, 4),
        "stored_ms_per_frame": round(float(out["ms_per_frame"]), 4),
        "wall_s": round(t3 - t0 + record_s + fourier_s, 3),
        "split_s": {k: round(v, 3) for k, v in split.items()},
        "bootstrap_ms_per_frame": round(1e3 * mod_s / timer.n_modulated, 4) if timer.n_modulated else None,
        "unmodulated_ms_per_frame": round(1e3 * (loop_s - mod_s) / max(n - timer.n_modulated, 1), 4),
        "n_modulated_frames": timer.n_modulated,
        "breakdown_ms": {k: round(v, 4) for k, v in timer.breakdown_ms().items()},
        "floor_ms": round(floor["floor_ms"], 4), "floor_ratio": round(ms / floor["floor_ms"], 3),
        "fidelity": cfg.fidelity.name, "rate_hz": float(cfg.xao.rate_hz), "threads": 1,
        "machine": platform.processor() or platform.machine(),
    }


def format_run_bench(r: Dict[str, Any]) -> str:
    lines = [f"fidelity={r['fidelity']}: a whole run of {r['duration_s']:g} s ({r['frames']} frames) on 1 thread",
             f"  ms_per_frame   {r['ms_per_frame']:.3f} (stored in the record: {r['stored_ms_per_frame']:.3f}); "
             f"{r['floor_ratio']:.2f} x the machine floor ({r['floor_ms']:.3f} ms)"]
    if r["bootstrap_ms_per_frame"] is not None:
        lines.append(f"  modulated bootstrap: {r['bootstrap_ms_per_frame']:.3f} ms per frame over "
                     f"{r['n_modulated_frames']} frames; unmodulated {r['unmodulated_ms_per_frame']:.3f}")
    lines.append(f"  wall {r['wall_s']:.1f} s, split [s]:")
    for k, v in r["split_s"].items():
        lines.append(f"    {k:<20s} {v:.3f}")
    return "\n".join(lines)


def format_bench(r: Dict[str, Any]) -> str:
    lines = [f"fidelity={r['fidelity']} ({r['pupil_px']} px, {r['n_modes']} modes, {r['n_wavelengths']} wavelengths), "
             f"{r['frames']} frames from t={r['timed_from_s']:g} s (steady state: B-WFS "
             f"{'on' if r['bwfs_on'] else 'off'}) on 1 thread",
             f"  ms_per_frame   {r['ms_per_frame']:.3f} = {r['floor_ratio']:.2f} x the machine floor "
             f"({r['floor_ms']:.3f} ms: pyramid FFTs, reconstructor read, PIAAN coupling)"]
    for k, v in sorted(r["breakdown_ms"].items(), key=lambda kv: -kv[1]):
        lines.append(f"    {k:<14s} {v:.3f} ms")
    if r.get("adaptive_updates"):
        ups = ", ".join(f"{k} {v}" for k, v in r["adaptive_updates"].items())
        lines.append(f"  control law {r['control_law']}: timed after its first update; updates in the "
                     f"timed frames: {ups} (in the control share)")
    lines.append(f"  calibration_s  {r['calibration_s']:.1f} s: KL + R-WFS + B-WFS (compute time when built; "
                 f"load now {r['instrument_load_s']:.1f} s)")
    parts = ", ".join(f"{k} {v:.1f}" for k, v in r.get("calibration_parts_s", {}).items())
    lines.append(f"    parts [s]: {parts}; the modulated bootstrap sensor's matrix is extra: "
                 f"{r.get('bootstrap_calibration_s', 0.0):.1f} s")
    return "\n".join(lines)
