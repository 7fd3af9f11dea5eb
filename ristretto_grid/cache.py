"""On-disk cache of expensive, deterministic artefacts (KL basis, interaction matrices).

Artefacts are ``.npz`` files named by a hash of everything they depend on, under
``$RISTRETTO_CACHE`` (default ``~/.cache/ristretto_grid``). Writes are atomic (a temporary
file in the same folder, flushed to disk, then renamed over the name), so concurrent workers
computing the same artefact, on one host or on several sharing the folder, never read a
partial file and leave one complete entry (the last rename wins; all are identical, the
build being deterministic); the worst case is that each of them computes it once. A writer
killed mid-write leaves only its ``*.tmp.npz``, never a truncated entry. Entries are
readable by the group and others as the umask allows (a cache shared between users).

Every entry carries a content digest (:func:`digest_of`: SHA-256 over each array's name,
dtype, shape and bytes) in the comment of its zip file, where ``np.load`` does not see it.
A load recomputes it: an entry whose arrays do not match (damaged, or altered by whoever
can write the cache) or that has no digest is rebuilt, with a warning, as an unreadable
entry is. The digest does not stop someone who rewrites an entry together with its digest
(the cache folder's permissions do); it makes the calibration a run used visible: each
entry loaded or built is noted (:func:`recording`, :func:`used_digests`), for the run's
provenance to record.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional

import numpy as np

from .threads import one_blas_thread

CACHE_VERSION = 2   # 2: entries carry a content digest (older checkouts keep their own keys)

#: prefix of the digest in an entry's zip comment
_DIGEST_TAG = b"ristretto-sha256:"

#: key -> content digest of every entry this process loaded or built (its calibrations)
_USED: Dict[str, str] = {}
#: the open :func:`recording` scopes of this process, innermost last
_RECORDING: List[Dict[str, str]] = []

log = logging.getLogger(__name__)


class CachedArrays(dict):
    """The arrays of a cache entry (a dict), with its ``key`` and content ``digest``."""

    key: str = ""
    digest: str = ""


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


def digest_of(arrays: Dict[str, np.ndarray]) -> str:
    """SHA-256 of the arrays' names, dtypes, shapes and bytes (in name order), hex."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(json.dumps([name, a.dtype.str, list(a.shape)]).encode())
        h.update(a.reshape(-1).view(np.uint8))
    return h.hexdigest()


def stored_digest(path: Path) -> Optional[str]:
    """The digest written in an entry's zip comment, or None (none, or not a zip file)."""
    try:
        with zipfile.ZipFile(path) as z:
            comment = z.comment
    except (OSError, zipfile.BadZipFile):
        return None
    return comment[len(_DIGEST_TAG):].decode("ascii", "replace") if comment.startswith(_DIGEST_TAG) else None


def _note(key: str, digest: str) -> None:
    _USED[key] = digest
    for scope in _RECORDING:
        scope[key] = digest


@contextlib.contextmanager
def recording() -> Iterator[Dict[str, str]]:
    """Collect ``{key: digest}`` of the cache entries loaded or built inside the block (also in
    nested blocks): what an instrument's build used, for its runs' provenance."""
    scope: Dict[str, str] = {}
    _RECORDING.append(scope)
    try:
        yield scope
    finally:
        _RECORDING.remove(scope)


def used_digests() -> Dict[str, str]:
    """``{key: digest}`` of every cache entry this process has loaded or built."""
    return dict(_USED)


def _load(path: Path, key: str) -> Optional[CachedArrays]:
    """The entry's arrays if it is readable and matches its digest; else None (and the file
    removed, with a warning saying why)."""
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = CachedArrays({k: f[k] for k in f.files})
        want = stored_digest(path)
        got = digest_of(arrays)
        if want is None:
            why = "has no content digest"
        elif want != got:
            why = f"does not match its content digest (stored {want[:16]}..., computed {got[:16]}...)"
        else:
            arrays.key, arrays.digest = key, got
            return arrays
    except FileNotFoundError:
        return None
    except Exception as exc:  # corrupt or truncated file (any numpy / zip error): rebuild it
        why = f"is unreadable ({type(exc).__name__}: {exc})"
    log.warning("calibration cache file %s %s: rebuilt", path, why)
    path.unlink(missing_ok=True)
    return None


def cached_arrays(kind: str, inputs: Dict[str, Any], build: Callable[[], Dict[str, np.ndarray]],
                  enabled: bool = True) -> Dict[str, np.ndarray]:
    """Load the arrays of artefact ``kind`` for ``inputs``, building and saving them if absent
    (or damaged). Returns a :class:`CachedArrays` (a dict with ``key`` and ``digest``)."""
    key = key_of(kind, inputs)
    if not enabled or os.environ.get("RISTRETTO_NO_CACHE"):
        with one_blas_thread():
            arrays = CachedArrays(build())
        arrays.key, arrays.digest = key, digest_of(arrays)
        _note(key, arrays.digest)
        return arrays
    path = cache_dir() / (key + ".npz")
    if path.exists():
        loaded = _load(path, key)
        if loaded is not None:
            _note(key, loaded.digest)
            return loaded
    with one_blas_thread():   # the entry does not depend on the thread count of its writer
        arrays = CachedArrays(build())
    arrays.key, arrays.digest = key, digest_of(arrays)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.stem + ".", suffix=".tmp.npz")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **arrays)
            f.flush()
        with zipfile.ZipFile(tmp, "a") as z:   # the digest, where np.load does not look
            z.comment = _DIGEST_TAG + arrays.digest.encode("ascii")
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())   # mkstemp's 0600 would hide it from other users
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    _note(key, arrays.digest)
    return arrays
