"""The calibration cache under concurrency: processes building the same artefact at the same
time (as two workers of a sweep, on one host or on hosts sharing RISTRETTO_CACHE) leave one
complete, valid entry; a reader never sees a partial file; a writer killed mid-write leaves
no entry at all. Each entry carries a content digest: an altered, damaged or undigested entry
is rebuilt, and the digests of the entries used are recorded."""
from __future__ import annotations

import logging
import multiprocessing as mp
import os
import signal
import stat
import time
import zipfile
from pathlib import Path

import numpy as np

from ristretto_grid import cache

INPUTS = {"n": 400, "seed": 3}


def _arrays():
    rng = np.random.default_rng(INPUTS["seed"])
    return {"basis": rng.standard_normal((INPUTS["n"], 2000)), "eig": np.arange(INPUTS["n"], dtype=float)}


def _build_slowly():
    time.sleep(1.0)                   # both builders are inside build() at the same time
    return _arrays()


def _worker(cache_dir: str, barrier, out) -> None:
    os.environ["RISTRETTO_CACHE"] = cache_dir
    barrier.wait(30)
    t0 = time.time()
    a = cache.cached_arrays("kl-test", INPUTS, _build_slowly)
    out.put((os.getpid(), t0, time.time(), float(a["basis"].sum())))


def test_two_processes_building_the_same_artefact_leave_one_valid_entry(tmp_path):
    ctx = mp.get_context("spawn")
    barrier, out = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(str(tmp_path), barrier, out)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    res = [out.get(timeout=5) for _ in procs]
    # both built (each took >= 1 s: neither found a finished entry) and overlapped in time
    assert all(t1 - t0 >= 1.0 for _, t0, t1, _ in res)
    assert max(t0 for _, t0, _, _ in res) < min(t1 for _, _, t1, _ in res)
    expected = _arrays()
    assert all(s == float(expected["basis"].sum()) for *_, s in res)
    files = sorted(tmp_path.iterdir())
    assert [f.name for f in files] == [cache.key_of("kl-test", INPUTS) + ".npz"], files
    with np.load(files[0], allow_pickle=False) as z:
        for k, v in expected.items():
            np.testing.assert_array_equal(z[k], v)
    assert stat.S_IMODE(files[0].stat().st_mode) & 0o044          # readable by others (umask 022)
    os.environ.pop("RISTRETTO_CACHE", None)


def _writer_loop(cache_dir: str, n: int) -> None:
    os.environ["RISTRETTO_CACHE"] = cache_dir
    path = Path(cache_dir) / (cache.key_of("kl-test", INPUTS) + ".npz")
    for _ in range(n):
        path.unlink(missing_ok=True)
        cache.cached_arrays("kl-test", INPUTS, _arrays)


def test_a_reader_never_sees_a_partial_entry_and_a_killed_writer_leaves_none(tmp_path, monkeypatch):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path))
    ctx = mp.get_context("spawn")
    w = ctx.Process(target=_writer_loop, args=(str(tmp_path), 15))
    w.start()
    expected = _arrays()
    path = tmp_path / (cache.key_of("kl-test", INPUTS) + ".npz")
    reads = 0
    while w.is_alive():
        if path.exists():
            try:
                with np.load(path, allow_pickle=False) as z:
                    np.testing.assert_array_equal(z["basis"], expected["basis"])
                reads += 1
            except FileNotFoundError:     # unlinked by the writer between exists() and open()
                pass
    w.join(60)
    assert w.exitcode == 0 and reads >= 1
    # a writer SIGKILLed while it writes: no entry under the name, the next call rebuilds
    path.unlink()
    w = ctx.Process(target=_writer_loop, args=(str(tmp_path), 1000))
    w.start()
    deadline = time.time() + 60
    while not list(tmp_path.glob("*.tmp.npz")) and time.time() < deadline:
        pass
    os.kill(w.pid, signal.SIGKILL)
    w.join(10)
    if path.exists():
        with np.load(path, allow_pickle=False) as z:
            np.testing.assert_array_equal(z["basis"], expected["basis"])
    a = cache.cached_arrays("kl-test", INPUTS, _arrays)
    np.testing.assert_array_equal(a["basis"], expected["basis"])


def _entry(tmp_path):
    return tmp_path / (cache.key_of("kl-test", INPUTS) + ".npz")


def test_an_entry_carries_its_content_digest_and_the_runs_can_record_it(tmp_path, monkeypatch):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path))
    expected = _arrays()
    with cache.recording() as used:
        built = cache.cached_arrays("kl-test", INPUTS, _arrays)
    digest = cache.digest_of(expected)
    assert built.digest == digest == cache.stored_digest(_entry(tmp_path))
    assert used == {built.key: digest} and cache.used_digests()[built.key] == digest
    with np.load(_entry(tmp_path), allow_pickle=False) as z:       # the digest is not an array
        assert sorted(z.files) == ["basis", "eig"]

    def never():
        raise AssertionError("rebuilt although cached and intact")

    with cache.recording() as used:
        loaded = cache.cached_arrays("kl-test", INPUTS, never)
    assert loaded.digest == digest and used == {loaded.key: digest} and sorted(loaded) == ["basis", "eig"]


def test_an_altered_or_undigested_entry_is_rebuilt_with_a_warning(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path))
    expected = _arrays()
    path = _entry(tmp_path)
    cache.cached_arrays("kl-test", INPUTS, _arrays)
    comment = zipfile.ZipFile(path).comment

    def altered():        # a valid npz with one value changed and the old digest kept
        bad = dict(expected, eig=expected["eig"].copy())
        bad["eig"][7] += 1e-9
        np.savez(path, **bad)
        with zipfile.ZipFile(path, "a") as z:
            z.comment = comment

    def undigested():     # written without a digest (by hand, or by an older version)
        np.savez(path, **expected)

    def flipped():        # bytes damaged in place
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(data)

    for damage, says in ((altered, "does not match its content digest"), (undigested, "has no content digest"),
                         (flipped, "")):
        damage()
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="ristretto_grid.cache"):
            got = cache.cached_arrays("kl-test", INPUTS, _arrays)
        assert any("rebuilt" in r.getMessage() and says in r.getMessage() for r in caplog.records), damage
        np.testing.assert_array_equal(got["eig"], expected["eig"])
        assert got.digest == cache.digest_of(expected) == cache.stored_digest(path)
