"""One run: ``simulate(config) -> xarray.Dataset`` (the record of :mod:`ristretto_grid.record`).

A run is a pure function of its resolved config: it reads no Hydra globals, no store and no
working directory. ``simulate`` normalises the config once (:func:`ristretto_grid.config.resolve`)
and hands the resolved :class:`~ristretto_grid.config.RunSpec` down; the builders take its
blocks. The expensive instrument (KL basis, interaction matrices, PIAAN design) is built once
per instrument config and cached on disk and in the process.
"""
from __future__ import annotations

import json
import math
import os
import socket
import time
import traceback
from pathlib import Path
from typing import Any, Dict

import numpy as np
import xarray as xr

from . import record
from .config import ConfigLike, RunSpec, resolve
from .control.loop import Divergence, FrameTimer, Loop
from .instrument import Instrument
from .threads import one_blas_thread


def prepare_instrument(config: ConfigLike) -> Instrument:
    """Build (or load from the cache) the instrument of ``config``; returns it."""
    with one_blas_thread():
        return Instrument.build(resolve(config))


def simulate(config: ConfigLike, *, progress: Any = None) -> xr.Dataset:
    """Run one configuration end to end and return its record.

    ``config``: a composed DictConfig, a plain dict, a :class:`RunConfig` or a resolved
    :class:`RunSpec`. ``progress``: True for a tqdm bar, a callable ``(done, total)``, or None.
    A run that diverges returns a record with ``status='diverged'`` and NaN numbers; an
    exception inside the simulator (instrument build or loop) is returned as ``status='failed'``
    with the exception's type and message in ``reason`` (configuration errors still raise
    :class:`ConfigError`, before any work).
    """
    spec = resolve(config)
    cfg = spec.config
    if cfg.model == "fourier":
        from .fourier.model import simulate_fourier   # local: the Fourier model is a separate, heavier import

        with one_blas_thread():
            return simulate_fourier(spec, progress=progress)
    wl_sci = list(cfg.piaan.wavelengths_m)
    attrs = {"run_id": spec.run_id, "instrument_id": spec.instrument_id,
             "seed": int(cfg.seed), "host": socket.gethostname(), "pid": os.getpid(),
             "duration_s": spec.duration_s}
    t_start = time.time()
    try:
        return _simulate_e2e(spec, wl_sci, attrs, t_start, progress)
    except Exception as exc:  # a run's own error becomes its record (documented above)
        tb = traceback.extract_tb(exc.__traceback__)
        where = f" (at {Path(tb[-1].filename).name}:{tb[-1].lineno})" if tb else ""
        return record.failed_record(record.STATUS_FAILED, f"{type(exc).__name__}: {exc}{where}", wl_sci,
                                    attrs={**attrs, "start_time": t_start, "end_time": time.time()})


def _simulate_e2e(spec: RunSpec, wl_sci: list, attrs: Dict[str, Any], t_start: float,
                  progress: Any) -> xr.Dataset:
    with one_blas_thread():
        tc = time.perf_counter()
        inst = Instrument.build(spec)
        calib_s = time.perf_counter() - tc
        attrs["calibration_digests"] = json.dumps(inst.calibration_digests, sort_keys=True)
        timer = FrameTimer()
        loop = Loop.from_config(inst, spec, timer=timer)
        bar = None
        cb = progress if callable(progress) else None
        if progress is True:
            from tqdm.auto import tqdm   # local: optional, only for an interactive progress bar

            bar = tqdm(total=loop.n_frames, unit="frame", desc="simulate", leave=False)
            cb = lambda done, total: bar.update(1)  # noqa: E731
        tw = time.perf_counter()
        try:
            out = loop.run(progress=cb)
        except Divergence as exc:
            wall = time.perf_counter() - tw
            return record.failed_record(record.STATUS_DIVERGED, exc.reason, wl_sci, extra={
                "t_end_s": exc.t_s, "wall_s": wall, "calibration_s": calib_s,
                "ms_per_frame": 1e3 * wall / max(timer.frames, 1)},
                attrs={**attrs, "start_time": t_start, "end_time": time.time()})
        finally:
            if bar is not None:
                bar.close()
    t_axis = out.pop("_time")
    dead = inst.hodm.dead_record()
    out["n_dead_actuators"] = len(dead["dead_actuators"])
    attrs["dead_actuators"] = str(dead["dead_actuators"])
    out["status"] = record.STATUS_OK
    out["reason"] = ""
    out["calibration_s"] = calib_s
    coords = {"time": t_axis}
    if "mode_residual_var" in out or "gain_rwfs" in out:
        coords["mode"] = np.arange(1, inst.n_modes + 1)
    if "psf_730" in out:
        ax = inst.psf.axis_lod
        coords["psf_y"] = ax
        coords["psf_x"] = ax
    if "psf_coronagraph" in out:
        fp = inst.focal
        coords.update(focal_y=fp.axis_lod0, focal_x=fp.axis_lod0, focal_mas=("focal_x", fp.axis_mas))
    if "_separation_lod0" in out:
        sep = out.pop("_separation_lod0")
        coords.update(separation=sep, separation_mas=("separation", sep * inst.focal.axis_mas[1] / inst.focal.axis_lod0[1]))
    if "_temporal_freq_hz" in out:
        coords.update(temporal_freq=out.pop("_temporal_freq_hz"), mode_bin=out.pop("_mode_bins"))
    if "_psd_k_cycles" in out:
        _add_psd_axes(spec, out, coords)
    if "_telemetry_time_s" in out:
        coords.update(telemetry_time=out.pop("_telemetry_time_s"), telemetry_mode=out.pop("_telemetry_mode"))
    attrs.update({"start_time": t_start, "end_time": time.time(),
                  "breakdown_ms": str(timer.breakdown_ms())})
    return record.make_record(out, wl_sci, coords=coords, attrs=attrs)


def _add_psd_axes(spec: RunSpec, out: Dict[str, Any], coords: Dict[str, Any]) -> None:
    """The residual PSD's axes, and beside it the Fourier model's per-term PSDs of the same
    configuration on the same axis (``fourier_psd``)."""
    from .fourier.model import PSD_TERMS, term_psd_profiles   # local: the Fourier model is a heavier import (numba)

    k = out.pop("_psd_k_cycles")
    wl = out.pop("_psd_wavelength_m")
    k2 = out.pop("_psd_k2d_cycles")
    kf, prof = term_psd_profiles(spec, wl)
    if kf.shape == k.shape and np.allclose(kf, k):
        out["fourier_psd"] = prof
        coords["psd_term"] = np.array(PSD_TERMS)
    coords.update(spatial_freq=k, psd_wavelength=wl, psd_ky=k2, psd_kx=k2)


def summary_dict(ds: xr.Dataset) -> Dict[str, Any]:
    """Scalar summary of a record (JSON-friendly)."""
    d: Dict[str, Any] = {"status": str(ds["status"].values), "reason": str(ds["reason"].values)}
    for name in ("wfe_nm", "wfe_low_order_nm", "wfe_open_loop_nm", "rho_star_mean", "rho_planet_mean",
                 "relative_integration_time", "n_relocks", "rwfs_modulated_fraction", "t_bwfs_switch_s",
                 "ms_per_frame", "wall_s", "calibration_s", "t_end_s"):
        if name in ds:
            v = float(ds[name].values)
            d[name] = v if math.isfinite(v) else None
    if "strehl" in ds:
        d["strehl"] = {f"{w * 1e9:.0f}nm": float(s) for w, s in zip(ds.wavelength.values, ds["strehl"].values)}
    d["run_id"] = ds.attrs.get("run_id")
    return d


def summary_text(ds: xr.Dataset) -> str:
    """Human-readable summary of a record."""
    s = summary_dict(ds)
    lines = [f"run {s['run_id']}: status {s['status']}" + (f" ({s['reason']})" if s["reason"] else "")]

    def fmt(name: str, unit: str, f: str = "{:.1f}") -> None:
        v = s.get(name)
        if v is not None:
            lines.append(f"  {name:<28s} {f.format(v)} {unit}")

    fmt("wfe_open_loop_nm", "nm RMS")
    fmt("wfe_nm", "nm RMS")
    fmt("wfe_low_order_nm", "nm RMS")
    if "strehl" in s and s["status"] == "ok":
        lines.append("  strehl                       " + "  ".join(f"{k}: {v:.3f}" for k, v in s["strehl"].items()))
    fmt("rho_star_mean", "(outer fibers, all wavelengths; requirement <= 1e-4)", "{:.3e}")
    fmt("rho_planet_mean", "(requirement >= 0.5)", "{:.3f}")
    fmt("relative_integration_time", "x requirement", "{:.2f}")
    if s["status"] == "ok" and "rho_star" in ds:
        lines.append("  rho_star per wavelength      " + "  ".join(
            f"{w * 1e9:.0f}nm: {v:.2e}" for w, v in zip(ds.wavelength.values, ds["rho_star"].isel(fiber=slice(1, None)).mean("fiber").values)))
    fmt("n_relocks", "re-acquisitions on the modulated sensor", "{:.0f}")
    fmt("rwfs_modulated_fraction", "of the frames on the modulated bootstrap sensor", "{:.3f}")
    fmt("t_bwfs_switch_s", "s (B-WFS hand-over)", "{:.3f}")
    fmt("ms_per_frame", "ms/frame", "{:.2f}")
    fmt("wall_s", "s (loop)", "{:.1f}")
    fmt("calibration_s", "s (instrument build/load)", "{:.1f}")
    return "\n".join(lines)


def save_record(ds: xr.Dataset, path: str) -> Path:
    """Save a record as Zarr (``.zarr``) or netCDF (``.nc``), by suffix."""
    p = Path(path)
    if p.suffix == ".zarr":
        ds.to_zarr(p, mode="w")
    elif p.suffix in (".nc", ".netcdf"):
        ds.to_netcdf(p)
    else:
        raise ValueError(f"{path}: use a .zarr or .nc suffix")
    return p
