"""Provenance of a sweep: code version, package versions, host and times.

The code version is ``git describe --always --dirty`` of the checkout the package runs from
(``dirty`` true when it has uncommitted changes), or the installed package version when it
is not a git checkout.

:func:`threadpools` lists the BLAS / LAPACK / OpenMP libraries numpy and scipy run on (build,
version, architecture, threading layer) and their thread counts (``threadpoolctl``): what
decides whether two machines give bit-identical results.  The store keeps the creating
client's at ``threadpools`` and each sweep's (client and every worker) in ``history``.
"""
from __future__ import annotations

import datetime as _dt
import os
import socket
import subprocess
from functools import lru_cache
from importlib import metadata
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy  # noqa: F401  - the BLAS the runs use is loaded before threadpools() asks

PACKAGES = ("numpy", "scipy", "hcipy", "numba", "dask", "distributed", "dask-jobqueue",
            "xarray", "zarr", "numcodecs", "hydra-core", "omegaconf", "threadpoolctl", "ristretto-grid")
#: Environment variables that set thread counts (recorded with the thread pools).
THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
              "NUMBA_NUM_THREADS", "VECLIB_MAXIMUM_THREADS")
_POOL_KEYS = ("user_api", "internal_api", "prefix", "version", "architecture", "threading_layer",
              "num_threads", "filepath")


def now_iso() -> str:
    """Current UTC time, ISO 8601 with microseconds."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="microseconds")


@lru_cache(maxsize=1)
def code_version() -> Tuple[str, bool]:
    """(version string, dirty flag) of the running code."""
    root = Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=root,
                             capture_output=True, text=True, timeout=10)
        top = subprocess.run(["git", "rev-parse", "--show-toplevel"], cwd=root,
                             capture_output=True, text=True, timeout=10)
        if out.returncode == 0 and top.returncode == 0 and Path(top.stdout.strip()).resolve() == root:
            v = out.stdout.strip()
            return v, v.endswith("-dirty")
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        return f"ristretto-grid {metadata.version('ristretto-grid')}", False
    except metadata.PackageNotFoundError:
        return "unknown", False


def package_versions() -> Dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def threadpools() -> List[Dict[str, Any]]:
    """BLAS/LAPACK/OpenMP libraries loaded by numpy and scipy.linalg, with their build and
    thread count (``threadpoolctl.threadpool_info()``), plus the thread environment variables
    (one entry ``{"user_api": "env", ...}``). ``[{"user_api": "unknown", "error": ...}]``
    when threadpoolctl is not installed."""
    try:
        # local: loads scipy's BLAS before asking, only when provenance is recorded
        import scipy.linalg  # noqa: F401
    except ImportError:   # pragma: no cover - scipy is a dependency
        pass
    try:
        from threadpoolctl import threadpool_info  # local: a missing threadpoolctl is reported, not fatal
    except ImportError as exc:   # pragma: no cover
        return [{"user_api": "unknown", "error": f"threadpoolctl not installed ({exc})"}]
    pools = [{k: (str(v) if v is not None and not isinstance(v, (int, float, str, bool)) else v)
              for k, v in info.items() if k in _POOL_KEYS} for info in threadpool_info()]
    env = {k: os.environ[k] for k in THREAD_ENV if k in os.environ}
    pools.append({"user_api": "env", "cpu_count": os.cpu_count(), **env})
    return pools


def provenance() -> Dict[str, object]:
    v, dirty = code_version()
    return {"code_version": v, "code_dirty": dirty, "package_versions": package_versions(),
            "threadpools": threadpools(), "host": socket.gethostname(), "time": now_iso()}
