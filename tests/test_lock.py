"""The store lock goes by the store's identity, not the path string: a symlink or a bind
mount to a store being written is refused; a lock is taken over only when it provably
belongs to a dead process of this host, boot and pid namespace."""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import pytest

from ristretto_grid.grid import executor as gexec
from ristretto_grid.grid import lock as glock
from ristretto_grid.grid.lock import StoreLock, StoreLocked, lock_path
from ristretto_grid.grid.sweeper import Sweep

FAKE = "cluster.runner=ristretto_grid.grid.testing:fake_simulate"

HOLDER = r"""
import sys, time
from ristretto_grid.grid.lock import StoreLock
lk = StoreLock(sys.argv[1], command="holder").acquire()
lk.pin()
print("held", flush=True)
time.sleep(120)
"""


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _record(**kw):
    rec = {"pid": _dead_pid(), "host": socket.gethostname(), "boot_id": glock.boot_id(),
           "pid_ns": glock.pid_namespace(), "token": "t" * 32, "time": time.time(),
           "time_iso": "then", "command": "old sweep"}
    rec.update(kw)
    return rec


def test_a_symlink_to_a_locked_store_or_to_its_folder_is_refused(tmp_path, monkeypatch):
    real = tmp_path / "data" / "s.zarr"
    real.mkdir(parents=True)
    alias = tmp_path / "alias.zarr"
    alias.symlink_to(real)
    folder_alias = tmp_path / "results"
    folder_alias.symlink_to(tmp_path / "data")
    assert lock_path(alias) == lock_path(folder_alias / "s.zarr") == lock_path(real)
    with StoreLock(real, command="first sweep"):
        for other in (alias, folder_alias / "s.zarr"):
            with pytest.raises(StoreLocked, match="first sweep"):
                StoreLock(other).acquire()
        # a whole sweep through the symlink is refused before its cluster starts
        started = []
        monkeypatch.setattr(gexec.Executor, "__enter__", lambda self: started.append(1) or self)
        with pytest.raises(StoreLocked, match="first sweep"):
            Sweep(["grid=smoke", FAKE, f"store={alias}"]).run()
        assert not started
    assert not lock_path(real).exists() and not (tmp_path / "alias.zarr.lock").exists()
    # a store not created yet, reached through a symlinked folder: one lock file too
    with StoreLock(folder_alias / "new.zarr"):
        assert (tmp_path / "data" / "new.zarr.lock").exists()
        with pytest.raises(StoreLocked):
            StoreLock(tmp_path / "data" / "new.zarr").acquire()


def test_a_lock_held_by_another_process_through_a_symlink_is_refused_until_it_dies(tmp_path):
    real = tmp_path / "s.zarr"
    real.mkdir()
    alias = tmp_path / "alias.zarr"
    alias.symlink_to(real)
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(real)], stdout=subprocess.PIPE, text=True,
                         env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    try:
        assert p.stdout.readline().strip() == "held"
        with pytest.raises(StoreLocked, match=f"pid {p.pid}"):
            StoreLock(alias).acquire()
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait(30)
    with StoreLock(alias) as lk:                 # its process died: taken over
        assert lk.taken_over["pid"] == p.pid
        assert json.loads(lock_path(real).read_text())["token"] == lk.token


def _bind_mount(src, dst) -> str:
    """'' once ``dst`` is a bind mount of ``src``, else why not."""
    if os.geteuid() != 0 or not shutil.which("mount"):
        return "a bind mount needs root and mount(8)"
    r = subprocess.run(["mount", "--bind", str(src), str(dst)], capture_output=True, text=True, timeout=30)
    return "" if r.returncode == 0 else f"mount --bind failed: {r.stderr.strip()}"


def test_a_bind_mount_of_a_locked_store_is_refused(tmp_path):
    real = tmp_path / "data" / "s.zarr"
    real.mkdir(parents=True)
    (real / "zarr.json").write_text("{}")
    alias = tmp_path / "mnt" / "other-name.zarr"
    alias.mkdir(parents=True)
    why = _bind_mount(real, alias)
    if why:
        pytest.skip(why)
    try:
        assert (alias / "zarr.json").exists() and lock_path(alias) != lock_path(real)
        assert glock.store_identity(alias) == glock.store_identity(real)
        with StoreLock(real, command="first sweep") as lk:
            rec = json.loads(lk.path.read_text())
            assert (rec["store_dev"], rec["store_ino"]) == glock.store_identity(real)
            with pytest.raises(StoreLocked, match="another path"):
                StoreLock(alias).acquire()
            assert not lock_path(alias).exists()          # the refused sweep left nothing
        with StoreLock(alias):                           # once released, the alias may take it
            with pytest.raises(StoreLocked):
                StoreLock(real).acquire()
    finally:
        subprocess.run(["umount", str(alias)], capture_output=True, timeout=30)


def test_the_identity_lock_is_keyed_by_the_directory_not_its_lock_file(tmp_path, monkeypatch):
    # A path to the same directory whose lock file is elsewhere (what a bind mount gives, done
    # here without root): the directory's own lock refuses the second sweep.
    store = tmp_path / "s.zarr"
    store.mkdir()
    first = StoreLock(store).acquire()
    try:
        elsewhere = tmp_path / "elsewhere"
        monkeypatch.setattr(glock, "lock_path", lambda s: elsewhere / "s.zarr.lock")
        with pytest.raises(StoreLocked, match=f"inode {store.stat().st_ino}"):
            StoreLock(store).acquire()
        assert not (elsewhere / "s.zarr.lock").exists()
    finally:
        first.release()
        monkeypatch.undo()
    # a store created after its lock was taken gets its identity lock from pin()
    new = tmp_path / "new.zarr"
    lk = StoreLock(new).acquire()
    try:
        new.mkdir()
        lk.pin()
        monkeypatch.setattr(glock, "lock_path", lambda s: elsewhere / "new.zarr.lock")
        with pytest.raises(StoreLocked, match="another path"):
            StoreLock(new).acquire()
        monkeypatch.undo()
    finally:
        lk.release()
    with StoreLock(new):
        pass


def test_a_lock_of_another_boot_or_pid_namespace_with_this_hostname_is_never_taken_over(tmp_path):
    store = tmp_path / "s.zarr"
    for other in ({"boot_id": "00000000-0000-0000-0000-000000000000"}, {"boot_id": None},
                  {"pid_ns": "pid:[1]"}):
        rec = _record(**other)              # this hostname, a dead pid here: but not this machine
        lock_path(store).write_text(json.dumps(rec))
        assert not glock.is_stale(glock.read_lock(store))
        with pytest.raises(StoreLocked, match="another machine or container"):
            StoreLock(store).acquire()
        assert json.loads(lock_path(store).read_text()) == rec      # left as it was
    # the same host, boot and pid namespace with the pid gone: stale, taken over
    rec = _record()
    lock_path(store).write_text(json.dumps(rec))
    with StoreLock(store) as lk:
        assert lk.taken_over["token"] == rec["token"]
        mine = json.loads(lock_path(store).read_text())
        assert mine["boot_id"] == glock.boot_id() and mine["pid"] == os.getpid()
        assert len(mine["token"]) == 32 and mine["token"] != rec["token"]
    # another host name: never, whatever its pid
    lock_path(store).write_text(json.dumps(_record(host="elsewhere")))
    with pytest.raises(StoreLocked, match="elsewhere"):
        StoreLock(store).acquire()
    # a lock of an older version (no boot id): the host name and pid decide, as they did
    lock_path(store).write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname(), "time": 1}))
    with StoreLock(store) as lk:
        assert lk.taken_over["time"] == 1


def test_release_removes_only_its_own_lock(tmp_path):
    store = tmp_path / "s.zarr"
    lk = StoreLock(store).acquire()
    other = dict(json.loads(lock_path(store).read_text()), token="x" * 32)   # same pid, another lock
    lock_path(store).write_text(json.dumps(other))
    lk.release()
    assert json.loads(lock_path(store).read_text())["token"] == "x" * 32
