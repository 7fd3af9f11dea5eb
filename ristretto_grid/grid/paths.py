"""Checks of a results-store path before any work: one clear message naming the path.

``check_readable(path)`` (``status``, ``show``, ``plot``, ``compare``, ``bless``) and
``check_writable(path)`` (``sweep``, before the cluster starts) raise
:class:`StorePathError` (a :class:`~ristretto_grid.config.ConfigError`: exit status 2 on the
command line) for a path that does not exist, is a regular file, is not a results store,
has an unreadable or garbled root ``zarr.json``, or (for writing) lies on a read-only or
forbidden file system.
"""
from __future__ import annotations

import errno
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from ..config import ConfigError


class StorePathError(ConfigError):
    """A store path that cannot be used (the message names it and says why)."""


def _root_attrs(path: Path) -> dict:
    meta = path / "zarr.json"
    try:
        text = meta.read_text()
    except OSError as exc:
        raise StorePathError(f"cannot read {meta}: {exc.strerror or exc}") from exc
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise StorePathError(f"{meta} is not valid JSON ({exc}): the store's root metadata is damaged") from exc
    if not isinstance(doc, dict):
        raise StorePathError(f"{meta} is not Zarr metadata (a JSON object expected)")
    return doc.get("attributes") or {}


def check_readable(path: Any) -> Path:
    """``path`` as a Path when it is a results store that can be read; else StorePathError."""
    p = Path(path)
    if not p.exists():
        raise StorePathError(f"no results store at {p} (no such file or directory)")
    if not p.is_dir():
        raise StorePathError(f"{p} is a file, not a results store (a Zarr folder)")
    if not (p / "zarr.json").exists():
        raise StorePathError(f"no results store at {p} (the folder has no zarr.json)")
    if _root_attrs(p).get("ristretto_store") is None:
        raise StorePathError(f"{p} is a Zarr store but not a ristretto_grid results store")
    return p


def _probe(directory: Path) -> None:
    """Create and remove a file in ``directory`` (OSError when it cannot be written)."""
    fd, name = tempfile.mkstemp(prefix=".ristretto-probe-", dir=str(directory))
    os.close(fd)
    os.unlink(name)


def check_writable(path: Any) -> Path:
    """``path`` as a Path when a sweep can create or extend a store there (and its lock beside
    it); else StorePathError. Nothing is created but a probe file beside the store (where the
    lock goes), removed at once."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise StorePathError(f"store={p} is a regular file, not a results store (a Zarr folder): "
                             "give another store=PATH")
    if p.is_dir() and (p / "zarr.json").exists():
        check_readable(p)
    elif p.is_dir() and any(p.iterdir()):
        raise StorePathError(f"store={p} is a folder that is not a results store (no zarr.json): "
                             "give an empty or new store=PATH")
    anc = p.parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise StorePathError(f"store={p}: {anc} is a file, not a folder")
    try:   # the lock goes beside the store: probe that folder (never inside a store being written)
        _probe(anc)
    except OSError as exc:
        raise StorePathError(f"store={p}: cannot write in {anc} ({_why(exc)})") from exc
    if p.is_dir() and not os.access(p, os.W_OK):
        raise StorePathError(f"store={p}: cannot write in it (permission denied or read-only)")
    return p


def _why(exc: OSError) -> str:
    return {errno.EROFS: "read-only file system", errno.EACCES: "permission denied",
            errno.EPERM: "operation not permitted", errno.ENOSPC: "no space left on device"}.get(
        exc.errno, exc.strerror or str(exc))
