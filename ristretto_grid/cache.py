"""On-disk cache of expensive, deterministic artefacts (KL basis, interaction matrices).

Artefacts are ``.npz`` files named by a hash of everything they depend on, under
``$RISTRETTO_CACHE`` (default ``~/.cache/ristretto_grid``). Writes are atomic (temporary
file + rename), so concurrent workers computing the same artefact never read a partial
file; the worst case is that two of them compute it once each.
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

CACHE_VERSION = 1


def cache_dir() -> Path:
    d = Path(os.environ.get("RISTRETTO_CACHE", Path.home() / ".cache" / "ristretto_grid"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def key_of(kind: str, inputs: Dict[str, Any]) -> str:
    """Hash of the inputs of an artefact (JSON-canonical), prefixed by its kind."""
    blob = json.dumps({"kind": kind, "v": CACHE_VERSION, **inputs}, sort_keys=True, default=float)
    return f"{kind}-{hashlib.sha256(blob.encode()).hexdigest()[:20]}"


def cached_arrays(kind: str, inputs: Dict[str, Any], build: Callable[[], Dict[str, np.ndarray]],
                  enabled: bool = True) -> Dict[str, np.ndarray]:
    """Load the arrays of artefact ``kind`` for ``inputs``, building and saving them if absent."""
    if not enabled or os.environ.get("RISTRETTO_NO_CACHE"):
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
    arrays = build()
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    os.close(fd)
    try:
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return arrays
