"""Fake runners for testing the sweep machinery without the simulator.

Each has the runner signature ``f(config: dict, progress=None) -> xarray.Dataset`` and
returns a record that follows :mod:`ristretto_grid.record`, with numbers that depend on
the config in a plausible way (Marechal Strehl from a fitting + servo-lag phase variance,
so rho_star grows with seeing, airmass and delay).  They are NOT physics: only the
bookkeeping of sweeps and stores is tested with them.

Environment (read on the worker; the sweep forwards every ``RISTRETTO_*`` variable):

``RISTRETTO_FAKE_DIR``     folder for marker files: ``run-<run_id>-<uuid>`` per call of a
                           runner, ``prepare-<instrument_id>-<uuid>`` per calibration
                           pre-warm, ``exited-<run_id>`` for :func:`exit_once`
``RISTRETTO_FAKE_SLEEP_S`` seconds each run sleeps (GIL released), default 0
``RISTRETTO_FAKE_GIL_S``   seconds :func:`hold_gil` holds the GIL, default 8
``RISTRETTO_FAKE_ALLOC_MB`` MiB :func:`allocate_on_p10` allocates (and touches), default 2048
"""
from __future__ import annotations

import ctypes
import os
import time
import uuid
from pathlib import Path
from typing import Any, Dict, Optional
import multiprocessing as mp
import resource
from multiprocessing import forkserver

import numpy as np
import xarray as xr

from .. import record as rrec
from ..config import ARCSEC_RAD, duration_s, instrument_id, run_id
from .executor import _allow_children, _release_fork_server


def _marker(prefix: str, ident: str) -> None:
    d = os.environ.get("RISTRETTO_FAKE_DIR")
    if d:
        Path(d).mkdir(parents=True, exist_ok=True)
        (Path(d) / f"{prefix}-{ident}-{uuid.uuid4().hex[:8]}").write_text(str(os.getpid()))


def _wavelengths(config: Dict[str, Any]) -> list:
    return [float(w) for w in config["piaan"]["wavelengths_m"]]


def fake_record(config: Dict[str, Any], rho_star_outer: Optional[float] = None) -> xr.Dataset:
    """A plausible record for ``config`` (deterministic given the config, seed included);
    ``rho_star_outer``: the outer fibers' rho_star instead (1 % seed noise)."""
    t0 = time.perf_counter()
    wl = np.asarray(_wavelengths(config))
    cond, xao = config["condition"], config["xao"]
    r0_500 = 0.98 * 500e-9 / (cond["seeing_arcsec"] * ARCSEC_RAD) * config["airmass"] ** -0.6
    d_act = 8.0 / config["fidelity"]["n_subap"]
    tau = (xao["delay_frames"] + 0.5) / xao["rate_hz"] / max(xao["gain"], 1e-3) ** 0.5
    tau0 = 0.314 * r0_500 / max(cond["wind_mps"], 1e-3)
    var_500 = 0.28 * (d_act / r0_500) ** (5 / 3) + (tau / tau0) ** (5 / 3)      # rad^2 at 500 nm
    var = var_500 * (500e-9 / wl) ** 2
    rng = np.random.default_rng(int(config["seed"]))
    strehl = np.exp(-var) * (1 + 0.01 * rng.standard_normal(wl.size))
    halo = (1 - np.exp(-var))
    rho_star = np.empty((rrec.N_FIBERS, wl.size))
    rho_star[0] = 0.8 * strehl
    rho_star[1:] = 2e-4 * halo * (1 + 0.05 * rng.standard_normal((rrec.N_FIBERS - 1, wl.size)))
    if rho_star_outer is not None:
        rho_star[1:] = rho_star_outer * (1 + 0.01 * rng.standard_normal((rrec.N_FIBERS - 1, wl.size)))
    rho_planet = np.empty_like(rho_star)
    rho_planet[0] = 0.01 * strehl
    rho_planet[1:] = 0.6 * strehl
    dur = duration_s(config)
    n_t = max(2, int(round(dur * xao["rate_hz"] / 10)))     # decimated by 10 frames: depends on rate
    wfe = np.sqrt(var_500) * 500 / (2 * np.pi)
    n_modes = int(min(config["fidelity"]["n_modes"], 50))
    y = np.linspace(-3, 3, 9)
    psf = np.exp(-(y[:, None] ** 2 + y[None, :] ** 2)) * float(strehl[2])
    values = {
        "rho_star": rho_star, "rho_planet": rho_planet, "strehl": strehl,
        "wfe_nm": wfe, "wfe_low_order_nm": 0.3 * wfe, "wfe_open_loop_nm": 10 * wfe,
        "wfe_nm_t": wfe * (1 + 0.1 * rng.standard_normal(n_t)),
        "mode_residual_var": wfe ** 2 / np.arange(1, n_modes + 1),
        "psf_730": psf, "hodm_clipped": 0.0,
        "status": rrec.STATUS_OK, "reason": "",
        "t_end_s": dur, "t_converged_s": min(0.1, dur / 2),
        "calibration_s": 0.0,
    }
    # the focal plane, residual and temporal PSDs on small axes (same names and dims as the e2e record)
    sep = np.arange(6) * 0.5
    contrast = 1e-3 * halo[:, None] * np.exp(-sep[None, :]) + 1e-6
    kf = np.arange(6) * 0.5
    psd_k = np.where(kf > 0, 1e-16 * (kf + 0.5) ** -2.0, np.nan) * float(var_500)
    f_t = np.arange(5) * xao["rate_hz"] / 8
    values.update({
        "psf": np.repeat(psf[None].astype(np.float32), wl.size, axis=0),
        "psf_coronagraph": np.repeat((psf * 1e-3)[None].astype(np.float32), wl.size, axis=0),
        "contrast_mean": contrast, "contrast_std": 0.5 * contrast, "contrast_max": 3 * contrast,
        "contrast_2lod": float(np.mean(contrast[:, 4])),
        "residual_psd": np.stack([psd_k, psd_k]),
        "residual_psd_2d": np.full((2, 3, 3), 1e-16, dtype=np.float32),
        "fourier_psd": np.stack([np.stack([psd_k, psd_k]) * (0.5 if t == "total" else 0.1) for t in rrec.PSD_TERMS]),
        "temporal_psd": np.tile(1e-21 * (1 + f_t / 100.0), (3, 1)),
        "rejection2": np.tile(np.minimum((f_t / 200.0) ** 2, 2.0), (3, 1)),
    })
    n_frames = max(1, int(round(dur * xao["rate_hz"])))
    tel = {}
    if "record" in config and config["record"]["telemetry"]:     # record.telemetry: the loop's variables
        every = int(config["record"]["telemetry_every_frames"])
        n_s, n_m = (n_frames - 1) // every + 1, min(n_modes, 20)
        for name in ("telemetry_residual", "telemetry_hodm", "telemetry_lodm", "telemetry_rwfs", "telemetry_bwfs"):
            values[name] = (1e-9 * rng.standard_normal((n_s, n_m))).astype(np.float32)
        tel = {"telemetry_time": np.arange(n_s) * every / xao["rate_hz"], "telemetry_mode": np.arange(1, n_m + 1)}
    wall = time.perf_counter() - t0
    values["wall_s"] = wall
    values["ms_per_frame"] = 1e3 * wall / n_frames
    coords = {"time": np.arange(n_t) * 10 / xao["rate_hz"], "mode": np.arange(1, n_modes + 1),
              "psf_y": y, "psf_x": y, "focal_y": y, "focal_x": y, "separation": sep, "spatial_freq": kf,
              "psd_wavelength": np.array([1.6e-6, 7.3e-7]), "psd_kx": np.arange(3.0), "psd_ky": np.arange(3.0),
              "temporal_freq": f_t, **tel}
    return rrec.make_record(values, wl, coords=coords, attrs={"runner": "ristretto_grid.grid.testing"})


def fake_meta(i: int) -> Dict[str, Any]:
    """Run metadata as the sweep stores it with a record (host, worker, times, attempts), for run ``i``."""
    return {"host": "h", "worker": "w", "start_time": "2026-01-01T00:00:00", "end_time": "2026-01-01T00:00:01",
            "run_wall_s": 1.5 + i, "attempts": 1, "code_version": "v1"}


def fake_simulate(config: Dict[str, Any], progress: Optional[Any] = None) -> xr.Dataset:
    """Fast fake run: a plausible record; diverges (status ``diverged``) when xao.gain >= 1.8."""
    _marker("run", run_id(config))
    sleep = float(os.environ.get("RISTRETTO_FAKE_SLEEP_S", "0") or 0)
    if sleep > 0:
        time.sleep(sleep)
    if config["xao"]["gain"] >= 1.8:
        return rrec.failed_record(rrec.STATUS_DIVERGED, "loop diverged: residual above 1 rad RMS at 1600 nm",
                                  _wavelengths(config))
    return fake_record(config)


#: The known optimum of :func:`fake_optimum` (and its best rho_star_mean at seeing 0.5 arcsec).
FAKE_OPTIMUM = {"xao.gain": 0.62, "xao.bwfs.phase_shift_rad": 1.1, "xao.delay_frames": 1}
FAKE_OPTIMUM_RHO = 1e-5


def fake_optimum_rho(config: Dict[str, Any]) -> float:
    """rho_star_mean of :func:`fake_optimum` without its noise: a bowl around
    :data:`FAKE_OPTIMUM` (widths 0.2 in gain, 0.4 rad in phase shift; delay 2 costs x1.5),
    scaled by (seeing / 0.5 arcsec)^2."""
    x = config["xao"]
    bowl = (1 + ((x["gain"] - FAKE_OPTIMUM["xao.gain"]) / 0.2) ** 2
            + ((x["bwfs"]["phase_shift_rad"] - FAKE_OPTIMUM["xao.bwfs.phase_shift_rad"]) / 0.4) ** 2)
    delay = 1.5 ** (x["delay_frames"] - FAKE_OPTIMUM["xao.delay_frames"])
    return FAKE_OPTIMUM_RHO * bowl * delay * (config["condition"]["seeing_arcsec"] / 0.5) ** 2


def fake_optimum(config: Dict[str, Any], progress: Optional[Any] = None) -> xr.Dataset:
    """A fake runner with a known optimum (:data:`FAKE_OPTIMUM`, :func:`fake_optimum_rho`; 1 %
    seed noise) for testing design searches; diverges when xao.gain >= 1.2. Sleeps
    RISTRETTO_FAKE_SLEEP_S, then leaves its ``run-<run_id>`` marker: a run killed before it
    finished leaves none."""
    sleep = float(os.environ.get("RISTRETTO_FAKE_SLEEP_S", "0") or 0)
    if sleep > 0:
        time.sleep(sleep)
    _marker("run", run_id(config))
    if config["xao"]["gain"] >= 1.2:
        return rrec.failed_record(rrec.STATUS_DIVERGED, "loop diverged (fake: gain >= 1.2)", _wavelengths(config))
    return fake_record(config, rho_star_outer=fake_optimum_rho(config))


def prepare_instrument(config: Dict[str, Any]) -> None:
    """Fake calibration pre-warm: only leaves a ``prepare-<instrument_id>`` marker, and a
    ``calibjobs-<instrument_id>`` one holding the ``RISTRETTO_CALIB_JOBS`` it was given."""
    _marker("prepare", instrument_id(config))
    d = os.environ.get("RISTRETTO_FAKE_DIR")
    if d:
        (Path(d) / f"calibjobs-{instrument_id(config)}-{uuid.uuid4().hex[:8]}").write_text(
            os.environ.get("RISTRETTO_CALIB_JOBS", ""))


def raise_on_p90(config: Dict[str, Any], progress: Optional[Any] = None) -> xr.Dataset:
    """Raises ``ValueError`` for condition p90, else as :func:`fake_simulate`."""
    if config["condition"]["name"] == "p90":
        _marker("run", run_id(config))
        raise ValueError(f"fake failure at seeing {config['condition']['seeing_arcsec']} arcsec")
    return fake_simulate(config, progress)


def exit_once(config: Dict[str, Any], progress: Optional[Any] = None) -> xr.Dataset:
    """Kills its process (``os._exit(13)``) on the first attempt of each run of condition
    p10 (needs RISTRETTO_FAKE_DIR to remember), then behaves as :func:`fake_simulate`."""
    d = os.environ.get("RISTRETTO_FAKE_DIR")
    if d and config["condition"]["name"] == "p10":
        flag = Path(d) / f"exited-{run_id(config)}"
        if not flag.exists():
            _marker("run", run_id(config))
            flag.write_text(str(os.getpid()))
            os._exit(13)
    return fake_simulate(config, progress)


def exit_always(config: Dict[str, Any], progress: Optional[Any] = None) -> xr.Dataset:
    """Kills its process (``os._exit(13)``) every time for condition p10."""
    if config["condition"]["name"] == "p10":
        _marker("run", run_id(config))
        os._exit(13)
    return fake_simulate(config, progress)


def allocate_on_p10(config: Dict[str, Any], progress: Optional[Any] = None) -> xr.Dataset:
    """For condition p10: allocates and touches RISTRETTO_FAKE_ALLOC_MB MiB (default 2048) in
    32 MiB steps, 10 ms apart (as a simulation whose arrays grow), keeps it for 5 s, then as
    :func:`fake_simulate`; other conditions as :func:`fake_simulate`."""
    if config["condition"]["name"] == "p10":
        _marker("run", run_id(config))
        total = int(float(os.environ.get("RISTRETTO_FAKE_ALLOC_MB", "2048")) * 2**20)
        step = 32 * 2**20
        held = []
        while sum(a.nbytes for a in held) < total:
            held.append(np.ones(step // 8))       # np.ones writes every page: resident
            time.sleep(0.01)
        time.sleep(5.0)
        del held
    return fake_simulate(config, progress)


def hold_gil_for(seconds: float) -> None:
    """Hold the GIL for ``seconds``: libc ``sleep`` called through ``ctypes.PyDLL``, which
    (unlike ``CDLL``) does not release the GIL around the call; no thread of this process
    runs Python meanwhile (so a Dask worker running this could not heartbeat)."""
    libc = ctypes.PyDLL(None)
    whole = int(seconds)
    if whole:
        libc.sleep(ctypes.c_uint(whole))
    frac = seconds - whole
    if frac > 0:
        libc.usleep(ctypes.c_uint(int(frac * 1e6)))


def hold_gil(config: Dict[str, Any], progress: Optional[Any] = None) -> xr.Dataset:
    """Holds the GIL for RISTRETTO_FAKE_GIL_S seconds (default 8), then as :func:`fake_simulate`."""
    hold_gil_for(float(os.environ.get("RISTRETTO_FAKE_GIL_S", "8")))
    return fake_simulate(config, progress)


def markers(directory: Any, prefix: str = "run") -> Dict[str, int]:
    """Count marker files by identity: ``{run_id: number of calls}``."""
    out: Dict[str, int] = {}
    for p in Path(directory).glob(f"{prefix}-*"):
        ident = p.name[len(prefix) + 1:].rsplit("-", 1)[0]
        out[ident] = out.get(ident, 0) + 1
    return out


# --------------------------------------------------------------------------- process probes
def probe_fork_server_release(conn: Any) -> None:
    """In a forkserver child: send (fd before, _release_fork_server(), fd after) of the
    fork server's "alive" pipe (tests pin the multiprocessing internals the executor uses)."""
    fs = forkserver._forkserver
    before = getattr(fs, "_forkserver_alive_fd", "absent")
    released = _release_fork_server()
    conn.send((before, released, getattr(fs, "_forkserver_alive_fd", "absent")))
    conn.close()


def _child_ok() -> None:
    pass


def probe_daemon_children(conn: Any) -> None:
    """In a daemonic process: send (refused before _allow_children, exit code of a child after)."""
    ctx = mp.get_context("spawn")
    try:
        ctx.Process(target=_child_ok).start()
        refused = ""
    except AssertionError as exc:
        refused = str(exc)
    _allow_children()
    p = ctx.Process(target=_child_ok)
    p.start()
    p.join(60)
    conn.send((refused, p.exitcode))
    conn.close()


def allocation_page_faults(config: Dict[str, Any], progress: Optional[Any] = None) -> Dict[str, Any]:
    """In a run process: the minor page faults per allocation of a fresh 1 MiB array (written,
    then freed, 200 times, as a frame's temporaries are) and the process's
    ``MALLOC_TRIM_THRESHOLD_`` (None: unset). glibc's defaults reuse the freed memory (a few
    faults per allocation after the first); with the Dask nanny's ``MALLOC_TRIM_THRESHOLD_=65536``
    every allocation is a new mapping: 256 faults per MiB."""
    a = np.ones(2**17)            # the first allocation raises glibc's dynamic mmap threshold
    del a
    n = 200
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(n):
        a = np.ones(2**17)        # 1 MiB, every page written
        del a
    f1 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    return {"faults_per_mib": (f1 - f0) / n, "malloc_trim_threshold": os.environ.get("MALLOC_TRIM_THRESHOLD_")}
