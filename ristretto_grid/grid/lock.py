"""A lock file that lets one sweep at a time write a store.

``<store>.lock`` (beside the store) is created with ``O_CREAT | O_EXCL`` and holds JSON:
pid, host, the process start time (Linux ``/proc/<pid>/stat``, to tell a reused pid),
the time it was taken and the command.  A lock is *stale*, and is taken over, when its
host is this host and its process is gone (or the pid now belongs to another process).
A lock held from another host is never taken over automatically: the message says who
holds it and which file to remove once that sweep is known to be dead.

An empty or unreadable lock (not JSON, no pid or host: e.g. created on a full file system,
whose content could not be written) is stale once it is older than :data:`GRACE_S` (a lock
being taken right now is empty for the microseconds between its creation and its write).
A sweep that cannot write its lock removes it and fails with the error.
"""
from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import Any, Dict, Optional


#: Age [s] after which an empty or unreadable lock file is stale.
GRACE_S = 2.0


class StoreLocked(RuntimeError):
    """Another sweep holds the store."""


def _proc_start(pid: int) -> Optional[str]:
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            stat = f.read().decode(errors="replace")
        return stat.rsplit(")", 1)[1].split()[19]     # field 22: starttime (clock ticks)
    except (OSError, IndexError):
        return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def lock_path(store: Path) -> Path:
    store = Path(store)
    return store.with_name(store.name + ".lock")


def read_lock(store: Path) -> Optional[Dict[str, Any]]:
    """Contents of the store's lock file, or None when unlocked."""
    p = lock_path(store)
    try:
        text = p.read_text()
        info = json.loads(text)
        if not isinstance(info, dict) or not isinstance(info.get("pid"), int) or not info.get("host"):
            raise ValueError("no pid and host")
        return info
    except FileNotFoundError:
        return None
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        try:
            age = time.time() - p.stat().st_mtime
        except OSError:
            age = 0.0
        what = "empty" if _size(p) == 0 else "unreadable"
        return {"pid": None, "host": None, "unreadable": True, "what": what, "age_s": age,
                "path": str(p)}


def _size(p: Path) -> int:
    try:
        return p.stat().st_size
    except OSError:
        return -1


def is_stale(info: Dict[str, Any]) -> bool:
    """True when the lock's process is known to be dead (same host only), or the lock file
    is empty or unreadable and older than :data:`GRACE_S`."""
    if info.get("unreadable"):
        # A lock being written right now is empty for a moment; an older one is stale.
        return float(info.get("age_s", 0.0)) > GRACE_S
    if info.get("host") != socket.gethostname():
        return False
    pid = info.get("pid")
    if not isinstance(pid, int) or not _pid_alive(pid):
        return True
    start = info.get("proc_start")
    return start is not None and _proc_start(pid) not in (None, start)


def describe(info: Dict[str, Any]) -> str:
    if info.get("unreadable"):
        return f"an {info.get('what', 'unreadable')} lock file {info.get('path', '')} ({info.get('age_s', 0):.0f} s old)"
    when = info.get("time_iso", "?")
    return f"pid {info.get('pid')} on {info.get('host')} since {when} ({info.get('command', '')})"


class StoreLock:
    """Context manager holding ``<store>.lock``; raises :class:`StoreLocked` if held."""

    def __init__(self, store: Path, command: Optional[str] = None) -> None:
        self.store = Path(store)
        self.path = lock_path(self.store)
        self.command = command if command is not None else " ".join(sys.argv)
        self.taken_over: Optional[Dict[str, Any]] = None
        self._held = False

    def _content(self) -> str:
        pid = os.getpid()
        return json.dumps({
            "pid": pid, "host": socket.gethostname(), "proc_start": _proc_start(pid),
            "time": time.time(), "time_iso": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": self.command,
        })

    def acquire(self) -> "StoreLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                info = read_lock(self.store) or {}
                if not is_stale(info):
                    raise StoreLocked(
                        f"store {self.store} is being written by another sweep: {describe(info)}. "
                        f"Wait for it to finish, or, if that sweep is dead, remove {self.path}")
                # Stale: take it over. Rename first, so that two takers cannot both win.
                grave = self.path.with_name(self.path.name + f".stale-{os.getpid()}")
                try:
                    os.replace(self.path, grave)
                except FileNotFoundError:
                    continue
                try:
                    moved: Optional[Dict[str, Any]] = json.loads(grave.read_text())
                    if not isinstance(moved, dict) or not isinstance(moved.get("pid"), int):
                        moved = None
                except (OSError, ValueError, UnicodeDecodeError):
                    moved = None
                if info.get("unreadable"):
                    conflict = moved is not None      # what we moved is a valid (new) lock
                else:
                    conflict = moved is None or moved.get("pid") != info.get("pid") or moved.get("time") != info.get("time")
                if conflict:
                    # Someone else took the stale lock between our read and our rename: put back.
                    try:
                        os.link(grave, self.path)
                    except OSError:
                        pass
                    grave.unlink(missing_ok=True)
                    continue
                grave.unlink(missing_ok=True)
                self.taken_over = info
                continue
            try:
                with os.fdopen(fd, "w") as f:
                    f.write(self._content())
                    f.flush()
                    os.fsync(f.fileno())
            except OSError:
                # e.g. ENOSPC: never leave an empty lock behind
                try:
                    self.path.unlink()
                except OSError:
                    pass
                raise
            self._held = True
            return self
        raise StoreLocked(f"could not take the lock {self.path} (contended)")

    def release(self) -> None:
        if not self._held:
            return
        self._held = False
        info = read_lock(self.store) or {}
        if info.get("pid") == os.getpid() and info.get("host") == socket.gethostname():
            try:
                self.path.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self) -> "StoreLock":
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()
