"""On-disk cache of expensive, deterministic artefacts (KL basis, interaction matrices).

Artefacts are ``.npz`` files named by a hash of everything they depend on, under
``$RISTRETTO_CACHE`` (default ``~/.cache/ristretto_grid``). Writes are atomic (a temporary
file in the same folder, flushed to disk, then renamed over the name), so concurrent workers
computing the same artefact, on one host or on several sharing the folder, never read a
partial file and leave one complete entry (the last rename wins; all are identical, the
build being deterministic); the worst case is that each of them computes it once. A writer
killed mid-write leaves only its ``*.tmp.npz``, never a truncated entry. Entries are
readable by the group and others as the umask allows (a cache shared between users).
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Dict

import numpy as np

from .threads import one_blas_thread

CACHE_VERSION = 1


def cache_dir() -> Path:
    d = Path(os.environ.get("RISTRETTO_CACHE", Path.home() / ".cache" / "ristretto_grid"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def _umask() -> int:
    """The process's umask, read without changing it (Linux /proc; else the usual 022)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def key_of(kind: str, inputs: Dict[str, Any]) -> str:
    """Hash of the inputs of an artefact (JSON-canonical), prefixed by its kind."""
    blob = json.dumps({"kind": kind, "v": CACHE_VERSION, **inputs}, sort_keys=True, default=float)
    return f"{kind}-{hashlib.sha256(blob.encode()).hexdigest()[:20]}"


def cached_arrays(kind: str, inputs: Dict[str, Any], build: Callable[[], Dict[str, np.ndarray]],
                  enabled: bool = True) -> Dict[str, np.ndarray]:
    """Load the arrays of artefact ``kind`` for ``inputs``, building and saving them if absent."""
    if not enabled or os.environ.get("RISTRETTO_NO_CACHE"):
        with one_blas_thread():
            return build()
    path = cache_dir() / (key_of(kind, inputs) + ".npz")
    if path.exists():
        try:
            with np.load(path, allow_pickle=False) as f:
                return {k: f[k] for k in f.files}
        except Exception as exc:  # corrupt or truncated file (any numpy / zip error): rebuild it
            logging.getLogger(__name__).warning("calibration cache file %s is unreadable (%s: %s): rebuilt",
                                                path, type(exc).__name__, exc)
            path.unlink(missing_ok=True)
    with one_blas_thread():   # the entry does not depend on the thread count of its writer
        arrays = build()
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem + ".", suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())   # mkstemp's 0600 would hide it from other users
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return arrays
