"""Interaction and command matrices of the wavefront sensors on the KL modes.

Interaction matrix D (n_signals x n_modes): push-pull of each KL mode at a small amplitude
in the linear regime, D[:, i] = (s(+a m_i) - s(-a m_i)) / (2 a), with ``a`` in metres of
OPD (so D is in signal units per metre of modal OPD RMS). Reconstructor R (n_modes x
n_signals): truncated pseudo-inverse (singular values below ``rcond`` x the largest are
dropped) or Tikhonov-regularised inverse. Both are float32 and cached on disk, keyed by a
hash of everything they depend on (the instrument config and the modal basis).

Parallel build: the columns of D are independent (one mode each), so D is built in
contiguous mode batches, one per process (:func:`parallel_columns`: forked children writing
into a shared buffer, the calling process doing the first batch). Every column is computed by
the same code on the same inputs whatever the batch, so a parallel D is bit-identical to the
serial one (``tests/test_calibration.py``). The number of processes is ``jobs``, else
``$RISTRETTO_CALIB_JOBS``, else the CPUs this process may use (:func:`calibration_jobs`); the
sweep's calibration pre-warm sets ``RISTRETTO_CALIB_JOBS`` to the cluster's slots per
instrument and its runs to 1.
"""
from __future__ import annotations

import ctypes
import mmap
import os
import signal
import sys
import time
import traceback
import warnings
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

from ..cache import cached_arrays
from ..threads import one_blas_thread


def push_pull_amplitude_m(wavelength_m: float, phase_rad: float = 0.01) -> float:
    """Push-pull amplitude [m OPD RMS] giving ``phase_rad`` RMS at the WFS wavelength."""
    return phase_rad * wavelength_m / (2 * np.pi)


#: environment variable: processes of a calibration (see :func:`calibration_jobs`)
JOBS_ENV = "RISTRETTO_CALIB_JOBS"


def usable_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):   # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def calibration_jobs(jobs: Optional[int] = None) -> int:
    """Processes to build a calibration with: ``jobs``, else ``$RISTRETTO_CALIB_JOBS``, else
    :func:`usable_cpus`; at least 1 and at most the usable CPUs. ValueError for a bad value."""
    if jobs is None:
        env = os.environ.get(JOBS_ENV, "").strip()
        if env:
            try:
                jobs = int(env)
            except ValueError:
                raise ValueError(f"{JOBS_ENV}={env!r}: an integer number of processes (>= 1)") from None
        else:
            jobs = usable_cpus()
    jobs = int(jobs)
    if jobs < 1:
        raise ValueError(f"calibration jobs={jobs}: at least 1 process")
    return min(jobs, usable_cpus())


def column_batches(n_cols: int, n_batches: int) -> List[Tuple[int, int]]:
    """``n_batches`` (or fewer, never empty) contiguous ``(lo, hi)`` column ranges covering
    ``range(n_cols)``, sizes differing by at most one (the larger first)."""
    if n_cols < 0 or n_batches < 1:
        raise ValueError(f"column_batches({n_cols}, {n_batches}): n_cols >= 0, n_batches >= 1")
    k = max(1, min(int(n_batches), int(n_cols)))
    q, r = divmod(int(n_cols), k)
    out, lo = [], 0
    for i in range(k):
        hi = lo + q + (1 if i < r else 0)
        out.append((lo, hi))
        lo = hi
    return out


def _die_with_parent() -> None:
    """Linux: SIGKILL this (forked) process when its parent dies, so no batch outlives a
    killed calibration."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))   # PR_SET_PDEATHSIG
    except Exception:   # pragma: no cover - not Linux
        pass


def parallel_columns(compute: Callable[[int, int], np.ndarray], n_rows: int, n_cols: int,
                     jobs: Optional[int] = None, dtype: Any = np.float32) -> np.ndarray:
    """The ``(n_rows, n_cols)`` matrix whose columns ``lo:hi`` are ``compute(lo, hi)``, built in
    ``calibration_jobs(jobs)`` contiguous column batches at once.

    Batches 2.. run in forked children (copy-on-write: the sensor and the modes are not copied
    or pickled) that write their columns into an anonymous shared buffer; this process
    computes batch 1 meanwhile. A child that fails is reported (its traceback on stderr) and
    its batch recomputed here, so the result never silently lacks columns. Without ``os.fork``
    (or with one job) everything runs here. Each batch process uses one BLAS thread.
    """
    dtype = np.dtype(dtype)
    batches = column_batches(n_cols, calibration_jobs(jobs))
    if len(batches) == 1 or not hasattr(os, "fork"):
        return np.ascontiguousarray(compute(0, n_cols), dtype=dtype)
    nbytes = max(1, n_rows * n_cols * dtype.itemsize)
    buf = mmap.mmap(-1, nbytes)                        # MAP_SHARED | MAP_ANONYMOUS: seen by children
    out = np.frombuffer(buf, dtype=dtype, count=n_rows * n_cols).reshape(n_rows, n_cols)
    sys.stdout.flush()
    sys.stderr.flush()
    children: Dict[int, Tuple[int, int]] = {}
    try:
        for lo, hi in batches[1:]:
            pid = os.fork()
            if pid == 0:                                # child: one batch, then leave at once
                code = 1
                try:
                    _die_with_parent()
                    with one_blas_thread():   # jobs processes already fill the CPUs
                        out[:, lo:hi] = compute(lo, hi)
                    code = 0
                except BaseException:
                    traceback.print_exc()
                finally:
                    try:
                        sys.stderr.flush()
                    finally:
                        os._exit(code)
            children[pid] = (lo, hi)
        lo, hi = batches[0]
        with one_blas_thread():   # jobs processes already fill the CPUs
            out[:, lo:hi] = compute(lo, hi)
        failed = []
        while children:
            pid, status = os.waitpid(next(iter(children)), 0)
            batch = children.pop(pid)
            if os.waitstatus_to_exitcode(status) != 0:
                failed.append(batch)
    finally:
        for pid in children:                           # only on an error here: stop the others
            try:
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
            except OSError:
                pass
    for lo, hi in failed:
        warnings.warn(f"calibration batch of columns {lo}:{hi} failed in its process "
                      "(traceback above); recomputed in this one", RuntimeWarning, stacklevel=2)
        out[:, lo:hi] = compute(lo, hi)
    result = np.array(out)                              # out of the shared buffer
    del out
    buf.close()
    return result


def cpu_s() -> float:
    """CPU time [s] of this process and of its reaped children (the forked batches)."""
    t = time.process_time()
    try:
        import resource   # local: Unix only (the except below is the fallback elsewhere)

        ru = resource.getrusage(resource.RUSAGE_CHILDREN)
        t += ru.ru_utime + ru.ru_stime
    except (ImportError, OSError):   # pragma: no cover - not Unix
        pass
    return t


def interaction_matrix(wfs: Any, modes: np.ndarray, amplitude_m: float,
                       progress: Optional[Any] = None, jobs: Optional[int] = 1) -> np.ndarray:
    """Push-pull interaction matrix of ``wfs`` on ``modes`` (n_modes x n_px**2, OPD m).

    ``jobs``: processes (mode batches, :func:`parallel_columns`; None: :func:`calibration_jobs`);
    the result does not depend on it. ``progress(done, total)`` is called by the first batch.
    """
    if jobs != 1:
        batches = column_batches(modes.shape[0], calibration_jobs(jobs))
        first = batches[0][1]

        def compute(lo: int, hi: int) -> np.ndarray:
            prog = None
            if progress is not None and lo == 0:
                prog = lambda i, n: progress(min(i * modes.shape[0] // max(first, 1), modes.shape[0]),
                                             modes.shape[0])
            return interaction_matrix(wfs, modes[lo:hi], amplitude_m, prog, jobs=1)

        return parallel_columns(compute, wfs.n_signals, modes.shape[0], len(batches))
    n_modes = modes.shape[0]
    D = np.empty((wfs.n_signals, n_modes), dtype=np.float32)
    opd = np.empty(modes.shape[1], dtype=np.float64)
    for i in range(n_modes):
        np.multiply(modes[i], amplitude_m, out=opd)
        sp = wfs.measure(opd)
        np.negative(opd, out=opd)
        sm = wfs.measure(opd)
        D[:, i] = (sp - sm) / (2 * amplitude_m)
        if progress is not None:
            progress(i + 1, n_modes)
    return D


def reconstructor(D: np.ndarray, rcond: float = 1e-3, regularisation: Optional[float] = None,
                  method: str = "gram") -> np.ndarray:
    """Modal reconstructor from an interaction matrix.

    ``regularisation=None``: truncated pseudo-inverse (relative singular-value cut ``rcond``).
    ``regularisation=alpha``: Tikhonov, R = (D^T D + alpha^2 s_max^2 I)^-1 D^T.

    ``method="gram"`` (default): from the eigen-decomposition of the float64 Gram matrix
    ``D^T D = V S^2 V^T``, ``R = V f(S) V^T D^T`` (the singular values of D are ``S``): 3-4x
    cheaper than the SVD for the tall D of the sensors (n_signals >> n_modes). With the cut at
    ``rcond = 1e-3`` the kept ``S^2`` span at most 1e6, so the float64 rounding of the Gram
    matrix costs at most ~1e-10 relative (the agreement with the SVD: docs/findings/loop-config.md).
    ``method="svd"``: ``numpy.linalg.svd`` (the reference).
    """
    D64 = np.asarray(D, dtype=np.float64)
    if method == "svd":
        U, s, Vt = np.linalg.svd(D64, full_matrices=False)
        if regularisation is None:
            keep = s > rcond * s[0]
            inv = np.zeros_like(s)
            inv[keep] = 1.0 / s[keep]
        else:
            lam = (regularisation * s[0]) ** 2
            inv = s / (s ** 2 + lam)
        R = (Vt.T * inv) @ U.T
        return R.astype(np.float32)
    if method != "gram":
        raise ValueError(f"method={method!r}: gram | svd")
    ev, V = np.linalg.eigh(D64.T @ D64)
    ev, V = ev[::-1], V[:, ::-1]                       # decreasing
    s = np.sqrt(np.maximum(ev, 0.0))
    w = np.zeros_like(s)                               # f(S) / S: R = V diag(w) V^T D^T
    if regularisation is None:
        keep = s > rcond * s[0]
        w[keep] = 1.0 / s[keep] ** 2
    else:
        lam = (regularisation * s[0]) ** 2
        w = 1.0 / (s ** 2 + lam)
    R = ((V * w) @ V.T) @ D64.T
    return R.astype(np.float32)


def calibrate_wfs(name: str, wfs: Any, modes: np.ndarray, wavelength_m: float,
                  cache_inputs: Dict[str, Any], rcond: float = 1e-3,
                  use_cache: bool = True, method: str = "push-pull",
                  jobs: Optional[int] = None) -> Dict[str, np.ndarray]:
    """Interaction matrix ``D``, reconstructor ``R`` and ``calibration_s`` for one WFS (cached).

    ``jobs``: processes building ``D`` in mode batches (None: :func:`calibration_jobs`, i.e.
    ``$RISTRETTO_CALIB_JOBS`` or the usable CPUs); ``D`` does not depend on it (bit-identical).
    ``calibration_s`` is the wall time of the build, ``calibration_cpu_s`` its CPU time (all
    processes), ``calibration_jobs`` the processes used (as recorded when it was built).

    ``method="push-pull"`` (the R-WFS and B-WFS): +-0.01 rad pokes of each mode.
    ``method="linear"``: the sensor's exact first-order response (``wfs.linear_response``; the
    pyramid has it), which push-pull approximates to O(0.01^2) = 1e-4 relative (measured in
    ``tests/test_wfs.py``) at half the cost: used for the 32-point modulated bootstrap sensor.
    """
    if method not in ("push-pull", "linear"):
        raise ValueError(f"method={method!r}: push-pull | linear")

    def build() -> Dict[str, np.ndarray]:
        t0, c0 = time.perf_counter(), cpu_s()
        n_jobs = calibration_jobs(jobs)
        amp = push_pull_amplitude_m(wavelength_m)
        if method == "push-pull":
            D = interaction_matrix(wfs, modes, amp, jobs=n_jobs)
        else:
            D = parallel_columns(lambda lo, hi: wfs.linear_response(modes[lo:hi]),
                                 wfs.n_signals, modes.shape[0], n_jobs)
        R = reconstructor(D, rcond=rcond)
        return {"D": D, "R": R, "calibration_s": np.array(time.perf_counter() - t0),
                "calibration_cpu_s": np.array(cpu_s() - c0), "calibration_jobs": np.array(n_jobs)}

    inputs = dict(cache_inputs)
    inputs.update({"wfs": name, "n_modes": int(modes.shape[0]), "rcond": float(rcond),
                   "method": "push-pull-0.01rad-v1" if method == "push-pull" else "linear-v1",
                   "reconstructor": "gram-v1"})
    return cached_arrays(f"calib-{name}", inputs, build, enabled=use_cache)
