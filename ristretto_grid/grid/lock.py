"""A lock that lets one sweep at a time write a store, whatever path leads to it.

Two locks, both held while a sweep writes:

* the *lock file* ``<store>.lock`` beside the store's real path (symlinks resolved, so a
  symlink to the store or to one of its folders leads to the same lock file), created with
  ``O_CREAT | O_EXCL``. It works across hosts on a shared file system and tells who holds
  the store (``status``, the refusal message);
* the *identity lock*: an exclusive ``flock`` on the store directory itself, i.e. on its
  (device, inode), taken as soon as the directory exists (:meth:`StoreLock.pin`). It refuses a
  second sweep that reaches the same directory by a path that no symlink resolution shows
  (a bind mount of the store, the same volume mounted at another path in a container on this
  host). The kernel drops it when its process dies, so it is never stale. File systems
  without ``flock`` on directories (some NFS set-ups) keep only the lock file.

The lock file holds JSON: pid, host, the boot id (``/proc/sys/kernel/random/boot_id``), the
pid namespace (``/proc/self/ns/pid``), the process start time (``/proc/<pid>/stat``, to tell a
reused pid), a random token, the store's device and inode, the time it was taken and the
command. The token tells a lock this process wrote from any other; the boot id and pid
namespace tell this host from another with the same name (two containers with one hostname,
a cloned VM): a pid is only meaningful in the boot and pid namespace it was read in.

A lock is *stale*, and is taken over, only when it provably belongs to a dead process: its
host, boot id and pid namespace are this process's and its pid is gone (or now belongs to a
process started later). A lock of another host, boot or pid namespace is never taken over
automatically, even under the same hostname: the message says who holds it and which file to
remove once that sweep is known to be dead. A lock file without a boot id is of an older
version of this program; it is stale when its host is this host and its pid is gone.

An empty or unreadable lock (not JSON, no pid or host: e.g. created on a full file system,
whose content could not be written) is stale once it is older than :data:`GRACE_S` (a lock
being taken right now is empty for the microseconds between its creation and its write).
A sweep that cannot write its lock removes it and fails with the error.
"""
from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import secrets
import socket
import sys
import time
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

log = logging.getLogger(__name__)

#: Age [s] after which an empty or unreadable lock file is stale.
GRACE_S = 2.0


class StoreLocked(RuntimeError):
    """Another sweep holds the store."""


def _read_first_line(path: str) -> Optional[str]:
    try:
        with open(path) as f:
            return f.readline().strip() or None
    except OSError:
        return None


def boot_id() -> Optional[str]:
    """This machine's boot id (Linux; None elsewhere): differs between hosts and reboots."""
    return _read_first_line("/proc/sys/kernel/random/boot_id")


def pid_namespace() -> Optional[str]:
    """This process's pid namespace (Linux: ``pid:[INODE]``): containers on one host differ."""
    try:
        return os.readlink("/proc/self/ns/pid")
    except OSError:
        return None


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


def real_store_path(store: Path) -> Path:
    """The store's path with every symlink resolved (also of a store not created yet)."""
    return Path(os.path.realpath(os.fspath(store)))


def lock_path(store: Path) -> Path:
    """``<store>.lock`` beside the store's real path."""
    real = real_store_path(store)
    return real.with_name(real.name + ".lock")


def store_identity(store: Path) -> Optional[Tuple[int, int]]:
    """(device, inode) of the store directory, or None while it does not exist."""
    try:
        st = os.stat(store)
    except OSError:
        return None
    return (st.st_dev, st.st_ino)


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
    except (OSError, ValueError, UnicodeDecodeError):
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


def same_machine(info: Dict[str, Any]) -> bool:
    """True when the lock was written on this host, in this boot and pid namespace, so that
    its pid can be checked here. A lock without a boot id (an older version's) is judged by
    its host name alone."""
    if info.get("host") != socket.gethostname():
        return False
    if "boot_id" not in info:
        return True
    return (info.get("boot_id") is not None and info.get("boot_id") == boot_id()
            and info.get("pid_ns") == pid_namespace())


def is_stale(info: Dict[str, Any]) -> bool:
    """True when the lock's process is known to be dead (same host, boot and pid namespace
    only: :func:`same_machine`), or the lock file is empty or unreadable and older than
    :data:`GRACE_S`."""
    if info.get("unreadable"):
        # A lock being written right now is empty for a moment; an older one is stale.
        return float(info.get("age_s", 0.0)) > GRACE_S
    if not same_machine(info):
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
    where = info.get("host")
    if info.get("host") == socket.gethostname() and "boot_id" in info and not same_machine(info):
        where = f"{where} (another machine or container with this host name, boot {info.get('boot_id')})"
    return f"pid {info.get('pid')} on {where} since {when} ({info.get('command', '')})"


def _same_lock(a: Optional[Dict[str, Any]], b: Dict[str, Any]) -> bool:
    """Whether two readings of a lock file are the same lock (its token; older locks: pid and time)."""
    if a is None:
        return False
    if "token" in a or "token" in b:
        return a.get("token") == b.get("token")
    return a.get("pid") == b.get("pid") and a.get("time") == b.get("time")


class StoreLock:
    """Context manager holding the store's lock file and identity lock; raises
    :class:`StoreLocked` if another sweep holds either."""

    def __init__(self, store: Path, command: Optional[str] = None) -> None:
        self.store = Path(store)
        self.path = lock_path(self.store)
        self.command = command if command is not None else " ".join(sys.argv)
        self.taken_over: Optional[Dict[str, Any]] = None
        self.token = secrets.token_hex(16)
        self._held = False
        self._dir_fd: Optional[int] = None

    def _content(self) -> str:
        pid = os.getpid()
        ident = store_identity(self.store)
        return json.dumps({
            "pid": pid, "host": socket.gethostname(), "boot_id": boot_id(), "pid_ns": pid_namespace(),
            "proc_start": _proc_start(pid), "token": self.token,
            "store": str(real_store_path(self.store)),
            "store_dev": ident[0] if ident else None, "store_ino": ident[1] if ident else None,
            "time": time.time(), "time_iso": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "command": self.command,
        })

    def pin(self) -> None:
        """Take the identity lock (an exclusive ``flock`` on the store directory) if the
        directory exists and it is not held yet: call it once the store has been created.
        StoreLocked when another process holds the directory through any path."""
        if self._dir_fd is not None:
            return
        try:
            fd = os.open(self.store, os.O_RDONLY | os.O_DIRECTORY)
        except OSError:
            return                      # no store directory yet
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            ident = store_identity(self.store)
            raise StoreLocked(
                f"store {self.store} (device {ident[0] if ident else '?'}, inode {ident[1] if ident else '?'}) "
                "is being written by another sweep that reached it by another path (a bind mount, another "
                "mount of the same file system): wait for that sweep to finish") from None
        except OSError as exc:
            os.close(fd)
            if exc.errno in (errno.ENOLCK, errno.EBADF, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL):
                log.debug("no flock on %s (%s): the lock file alone guards it", self.store, exc)
                return
            raise
        self._dir_fd = fd

    def _unpin(self) -> None:
        if self._dir_fd is not None:
            try:
                os.close(self._dir_fd)           # closing the descriptor drops the flock
            except OSError:
                pass
            self._dir_fd = None

    def acquire(self) -> "StoreLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._take_file()               # first: its refusal says who holds the store
        try:
            self.pin()                  # an existing store: refuse a sweep on it by any other path
        except BaseException:
            self.release()
            raise
        return self

    def _take_file(self) -> "StoreLock":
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
                    conflict = not _same_lock(moved, info)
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
            self._unpin()
            return
        self._held = False
        try:
            info = read_lock(self.store) or {}
            if info.get("token") == self.token:      # ours: never remove a lock another sweep took
                try:
                    self.path.unlink()
                except FileNotFoundError:
                    pass
        finally:
            self._unpin()

    def __enter__(self) -> "StoreLock":
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()
