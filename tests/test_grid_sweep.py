"""Sweeps on a real 2-worker Dask LocalCluster with the fake runners of grid/testing.py:
store contents, resume after Ctrl-C and SIGKILL of the client, failures, dying processes
and workers, a GIL-holding run beyond the heartbeat limit, the real simulator (when present)."""
from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ristretto_grid.grid import executor as gexec
from ristretto_grid.grid.lock import StoreLocked, lock_path
from ristretto_grid.grid.store import Store, cube, open_store
from ristretto_grid.grid.sweeper import Sweep
from ristretto_grid.grid.testing import fake_record, markers

RUNNER = "cluster.runner=ristretto_grid.grid.testing:"
from conftest import TTL_S   # noqa: E402  (the worker TTL of the shared test cluster)


# fixtures client (2-worker LocalCluster) and fake_dir: tests/conftest.py


def _done(store: Path) -> dict:
    try:
        return Store.open(store, mode="r").done()
    except Exception:
        return {}


def test_smoke_sweep_writes_a_store_that_reopens(client, fake_dir, tmp_path):
    store = tmp_path / "smoke.zarr"
    ov = ["grid=smoke", RUNNER + "fake_simulate", f"store={store}"]
    sw = Sweep(ov)
    res = sw.run(client=client)
    assert res.stored == 4 and res.counts["ok"] == 4 and res.retries == 0
    ds = open_store(store)
    assert dict(ds.sizes)["run"] == 4 and ds.sizes["fiber"] == 7 and ds.sizes["wavelength"] == 5
    assert set(ds["rho_star"].dims) == {"run", "fiber", "wavelength"}
    for p, rid in zip(sw.plan.points, ds["run"].values):
        assert rid == p.run_id
        want = fake_record(p.config)
        i = list(ds["run"].values).index(p.run_id)
        np.testing.assert_array_equal(ds["rho_star"].values[i], want["rho_star"].values)
        np.testing.assert_array_equal(ds["strehl"].values[i], want["strehl"].values)
        assert ds["condition"].values[i] == p.config["condition"]["name"]
        assert ds["seeing_arcsec"].values[i] == p.config["condition"]["seeing_arcsec"]
        assert ds["delay_frames"].values[i] == p.config["xao"]["delay_frames"]
        assert ds["gain"].values[i] == p.config["xao"]["gain"]
        assert ds["seed"].values[i] == 1 and ds["duration_s"].values[i] == 0.03
    assert list(ds["status"].values) == ["ok"] * 4
    assert all(ds["host"].values) and all(ds["worker"].values) and (ds["run_wall_s"].values > 0).all()
    assert all(s < e for s, e in zip(ds["start_time"].values, ds["end_time"].values))
    assert cube(ds)["rho_star"].dims == ("condition", "delay_frames", "fiber", "wavelength")
    # one call per run, one calibration pre-warm for the (single) instrument
    assert markers(fake_dir) == {p.run_id: 1 for p in sw.plan.points}
    assert markers(fake_dir, "prepare") == {sw.plan.points[0].instrument_id: 1}
    # the pre-warm calibrates with the cluster's 2 slots (its runs wait for it)
    assert [p.read_text() for p in fake_dir.glob("calibjobs-*")] == ["2"]
    # the same command again computes nothing
    res2 = Sweep(ov).run(client=client)
    assert res2.stored == 0 and res2.already_done == 4
    assert markers(fake_dir) == {p.run_id: 1 for p in sw.plan.points}
    assert len(open_store(store).attrs["history"]) == 2
    # a new axis: refused without --extend (tested in test_grid), with it only the new runs
    res3 = Sweep(ov + ["seed=1,2"], extend=True).run(client=client)
    assert res3.stored == 4 and res3.already_done == 4
    ds = open_store(store)
    assert ds.sizes["run"] == 8 and list(ds["seed"].values) == [1] * 4 + [2] * 4
    assert sum(markers(fake_dir).values()) == 8 and ds.attrs["cube_dims"][-1] == "seed"


def test_run_processes_do_not_inherit_the_nannys_malloc_trim_threshold(client):
    # Dask's nanny gives its worker MALLOC_TRIM_THRESHOLD_=65536; inherited by the run process,
    # every temporary array over 128 KiB gets fresh pages (docs/findings/executor.md). The run
    # processes start without it (grid/isolation.py, RUN_PROCESS_UNSET_ENV).
    worker_env = client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_"))
    assert set(worker_env.values()) == {"65536"}        # the premise: what the nanny sets
    workers = sorted(worker_env)
    for iso in ("forkserver", "spawn"):
        futs = [client.submit(gexec.execute, gexec.Task("run", "ristretto_grid.grid.testing:allocation_page_faults",
                                                         {}, run_id=f"{iso}-{i}", isolation=iso),
                              pure=False, workers=[w]) for i, w in enumerate(workers)]
        for r in client.gather(futs):
            assert r.outcome == "returned", r.error
            assert r.record["malloc_trim_threshold"] is None
            assert r.record["faults_per_mib"] < 16, r.record    # inherited: 257 (every page of every MiB)
    # the worker keeps its own setting
    assert set(client.run(lambda: os.environ.get("MALLOC_TRIM_THRESHOLD_")).values()) == {"65536"}


def test_raising_and_diverging_runs_are_stored_and_the_sweep_goes_on(client, fake_dir, tmp_path):
    store = tmp_path / "f.zarr"
    # p90 raises; gain 2.0 diverges (fake); the rest is ok
    res = Sweep(["grid=smoke", RUNNER + "raise_on_p90", "xao.gain=1.0,2.0", f"store={store}"]).run(client=client)
    assert res.counts == {"ok": 2, "diverged": 2, "failed": 4} and res.retries == 0
    ds = open_store(store)
    st, why = list(ds["status"].values), list(ds["reason"].values)
    for i, cond in enumerate(ds["condition"].values):
        if cond == "p90":
            assert st[i] == "failed" and why[i] == "ValueError: fake failure at seeing 1.26 arcsec"
            assert "raise_on_p90" in ds["traceback"].values[i]
            assert np.isnan(ds["rho_star"].values[i]).all()
        elif ds["gain"].values[i] == 2.0:
            assert st[i] == "diverged" and "diverged" in why[i]
        else:
            assert st[i] == "ok" and why[i] == "" and np.isfinite(ds["rho_star"].values[i]).all()
    assert sum(markers(fake_dir).values()) == 8          # nothing retried
    assert ds["time"].dims == ("time",)                  # failed runs do not stop the shared coordinate


def test_a_dying_run_process_is_retried_then_marked_failed(client, fake_dir, tmp_path):
    store = tmp_path / "x.zarr"
    sw = Sweep(["grid=smoke", RUNNER + "exit_once", f"store={store}"])
    res = sw.run(client=client)
    p10 = {p.run_id for p in sw.plan.points if p.coords["condition"] == "p10"}
    assert res.counts["ok"] == 4 and res.retries == len(p10) == 2
    calls = markers(fake_dir)
    assert calls == {p.run_id: (2 if p.run_id in p10 else 1) for p in sw.plan.points}
    ds = open_store(store)
    assert sorted(ds["run"].values) == sorted(p.run_id for p in sw.plan.points)    # no lost, no duplicate
    assert list(ds["status"].values) == ["ok"] * 4
    assert {r: a for r, a in zip(ds["run"].values, ds["attempts"].values)} == \
        {p.run_id: (2 if p.run_id in p10 else 1) for p in sw.plan.points}
    # always dying: bounded retries, then failed with the reason
    store2 = tmp_path / "y.zarr"
    res = Sweep(["grid=smoke", RUNNER + "exit_always", "cluster.max_attempts=2", "condition=p10",
                 f"store={store2}", "seed=7"]).run(client=client)
    assert res.counts["failed"] == 2 and res.retries == 2
    ds = open_store(store2)
    assert all(r == "run process died (exit code 13) (attempt 2 of 2; sweep --retry-failed recomputes it)"
               for r in ds["reason"].values)


def test_a_run_over_its_time_limit_is_killed_and_stored_failed(client, fake_dir, tmp_path, monkeypatch):
    monkeypatch.setenv("RISTRETTO_FAKE_SLEEP_S", "30")
    t0 = time.time()
    res = Sweep(["grid=smoke", RUNNER + "fake_simulate", "cluster.run_timeout_s=1.5", "condition=p10",
                 "xao.delay_frames=1", "xao.gain=1.0", f"store={tmp_path / 't.zarr'}"]).run(client=client)
    assert time.time() - t0 < 20 and res.counts["failed"] == 1 and res.retries == 0
    reason = open_store(tmp_path / "t.zarr")["reason"].values[0]
    assert reason.startswith("run exceeded cluster.run_timeout_s=1.5 s and was killed")
    # no "(attempt 1 of 3)": a timed-out run is not retried, and the reason says how to recompute it
    assert "attempt" not in reason and "not retried" in reason and "--retry-failed" in reason


def test_a_dying_worker_is_replaced_and_its_run_retried(client, fake_dir, tmp_path):
    store = tmp_path / "w.zarr"
    # isolation=none: the run executes in the worker itself, so os._exit kills the worker
    sw = Sweep(["grid=smoke", RUNNER + "exit_once", "cluster.isolation=none", f"store={store}", "seed=3"])
    res = sw.run(client=client)
    calls = markers(fake_dir)
    assert res.counts["ok"] == 4 and res.retries >= 2, (res, calls)
    ds = open_store(store)
    assert len(set(ds["run"].values)) == ds.sizes["run"] == 4 and list(ds["status"].values) == ["ok"] * 4
    # each p10 run died once then ran again. (A finished run whose result was still on a worker
    # that then died is recomputed by Dask: a run may be computed, never stored, twice.)
    for p in sw.plan.points:
        assert calls[p.run_id] >= (2 if p.coords["condition"] == "p10" else 1), calls
    client.wait_for_workers(2, timeout=60)            # the nannies restarted the dead workers


def test_gil_holding_run_longer_than_the_heartbeat_limit_survives(client, fake_dir, tmp_path, monkeypatch):
    hold = 8.0
    ttl = client.run_on_scheduler(lambda dask_scheduler: dask_scheduler.worker_ttl)
    assert ttl == TTL_S and max(ttl, 10 * 0.5) < hold     # scheduler.check_worker_ttl's effective limit
    monkeypatch.setenv("RISTRETTO_FAKE_GIL_S", str(hold))
    workers = set(client.nthreads())
    store = tmp_path / "g.zarr"
    t0 = time.time()
    res = Sweep(["grid=smoke", RUNNER + "hold_gil", "condition=p10", "xao.delay_frames=1", "xao.gain=1.0",
                 f"store={store}"]).run(client=client)
    assert time.time() - t0 > hold
    assert res.counts["ok"] == 1 and res.retries == 0
    ds = open_store(store)
    assert ds["attempts"].values[0] == 1 and ds["run_wall_s"].values[0] >= hold
    events = [e for _, e in client.get_events("scheduler") if e.get("action") == "worker-ttl-timed-out"]
    assert not events and set(client.nthreads()) == workers


@pytest.mark.slow
def test_control_the_same_run_in_the_worker_gets_it_killed(client, fake_dir, tmp_path, monkeypatch):
    """Shows the test above can fail: without the child process, the worker misses its
    heartbeats and the scheduler restarts it (kept out of the default run: ~20 s)."""
    monkeypatch.setenv("RISTRETTO_FAKE_GIL_S", "8")
    res = Sweep(["grid=smoke", RUNNER + "hold_gil", "condition=p10", "xao.delay_frames=1", "xao.gain=1.0",
                 "cluster.isolation=none", "cluster.max_attempts=1", f"store={tmp_path / 'c.zarr'}"]).run(client=client)
    assert res.counts["failed"] == 1
    assert any(e.get("action") == "worker-ttl-timed-out" for _, e in client.get_events("scheduler"))
    client.wait_for_workers(2, timeout=60)


def _wait_for(cond, timeout=90.0):
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            raise AssertionError(f"timed out after {time.time() - t0:.1f} s")
        time.sleep(0.1)


def test_interrupt_and_sigkill_of_the_client_lose_nothing_and_resume_exactly(client, join_client, tmp_path, monkeypatch):
    store = tmp_path / "k.zarr"
    ov = ["grid=smoke", "seed=1,2,3", RUNNER + "fake_simulate", f"store={store}"]
    cli = [sys.executable, "-m", "ristretto_grid.cli", "sweep", *ov, *join_client(), "--no-progress"]
    env = dict(os.environ, RISTRETTO_FAKE_DIR=str(tmp_path / "fake1"), RISTRETTO_FAKE_SLEEP_S="1.5")
    # 1. Ctrl-C: exits 130, releases its lock, keeps what it stored
    proc = subprocess.Popen(cli, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(lambda: len(_done(store)) >= 2)
        with pytest.raises(StoreLocked):          # a second sweep on the store meanwhile is refused
            Sweep(ov).run(client=client)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(60) == 130, proc.stderr.read()
    finally:
        proc.kill()
    assert not lock_path(store).exists()
    done1 = _done(store)
    assert 2 <= len(done1) < 12
    # 2. SIGKILL: no cleanup at all; the lock stays behind (stale)
    proc = subprocess.Popen(cli, env=env, stdout=subprocess.DEVNULL, stderr=open(tmp_path / "p2.err", "w"))
    try:
        _wait_for(lambda: len(_done(store)) >= len(done1) + 2)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        proc.kill()
    assert lock_path(store).exists()
    done2 = _done(store)
    assert set(done1) <= set(done2) and len(done2) < 12
    before = open_store(store)
    kept = {r: before["rho_star"].values[i].copy() for i, r in enumerate(before["run"].values) if r in done2}
    # 3. rerun: takes over the stale lock, computes exactly the runs that are not stored
    monkeypatch.setenv("RISTRETTO_FAKE_DIR", str(tmp_path / "fake2"))
    logs = []
    sw = Sweep(ov)
    res = sw.run(client=client, log=logs.append)
    assert any("stale lock" in m for m in logs)
    missing = {p.run_id for p in sw.plan.points} - set(done2)
    assert markers(tmp_path / "fake2") == {r: 1 for r in missing}
    assert res.stored == len(missing) and res.already_done == len(done2)
    ds = open_store(store)
    assert sorted(ds["run"].values) == sorted(p.run_id for p in sw.plan.points)
    assert list(ds["status"].values) == ["ok"] * 12
    for i, r in enumerate(ds["run"].values):
        if r in kept:
            np.testing.assert_array_equal(ds["rho_star"].values[i], kept[r])
    assert not lock_path(store).exists()
    # every start counts, across the interrupted, the killed and the resuming client: a run whose
    # runner was called twice (in flight when its client died) shows attempts >= 2
    calls = {r: markers(tmp_path / "fake1").get(r, 0) + markers(tmp_path / "fake2").get(r, 0)
             for r in ds["run"].values}
    attempts = dict(zip(ds["run"].values, ds["attempts"].values.tolist()))
    assert all(attempts[r] >= calls[r] >= 1 for r in calls), (attempts, calls)


@pytest.mark.skipif(importlib.util.find_spec("ristretto_grid.simulate") is None,
                    reason="the simulator (ristretto_grid.simulate) is not written yet")
def test_real_smoke_grid_end_to_end_on_the_embedded_cluster(tmp_path):
    store = tmp_path / "real.zarr"
    ov = ["grid=smoke", "fidelity=quick", "duration_s=0.02", "cluster.n_workers=2", f"store={store}"]
    res = Sweep(ov).run()                       # default runner, embedded LocalCluster
    assert res.stored == 4 and res.counts["failed"] == 0, open_store(store)["reason"].values
    ds = open_store(store)
    ok = ds["status"].values == "ok"
    assert ok.any()
    assert np.isfinite(ds["rho_star"].values[ok]).all() and np.isfinite(ds["strehl"].values[ok]).all()
    assert cube(ds)["rho_star"].shape == (2, 2, 7, 5)
    assert (ds["ms_per_frame"].values[ok] > 0).all()


def test_sigkill_of_the_client_leaves_no_run_process_behind(tmp_path):
    """Embedded cluster: the workers die with the client, and their run processes with them
    (instead of finishing an orphaned 60 s run)."""
    fake = tmp_path / "fake"
    env = dict(os.environ, RISTRETTO_FAKE_DIR=str(fake), RISTRETTO_FAKE_SLEEP_S="60")
    proc = subprocess.Popen([sys.executable, "-m", "ristretto_grid.cli", "sweep", "grid=smoke", RUNNER + "fake_simulate",
                             "cluster.n_workers=1", "cluster.prepare=none", f"store={tmp_path / 'o.zarr'}",
                             "--no-progress"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: any(fake.glob("run-*")), timeout=120)
        run_pid = int(next(fake.glob("run-*")).read_text())
        os.kill(run_pid, 0)                                   # the run is in progress
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        proc.kill()

    def gone() -> bool:
        try:
            os.kill(run_pid, 0)
        except ProcessLookupError:
            return True
        return False
    _wait_for(gone, timeout=20)


# --------------------------------------------------------------------------- batch use, retries
def test_progress_lines_and_the_dashboard_link_in_the_log(client, fake_dir, tmp_path):
    logs = []
    sw = Sweep(["grid=smoke", RUNNER + "fake_simulate", f"store={tmp_path / 'p.zarr'}"], heartbeat_s=0.0)
    sw.run(client=client, progress_lines=True, log=logs.append)
    assert any(m.startswith("Dask dashboard: ") for m in logs), logs
    done = [m for m in logs if m.startswith("[")]
    assert [m.split("]")[0] for m in done] == ["[1/4", "[2/4", "[3/4", "[4/4"]
    assert all(" ok condition=p" in m and "done" in m and "running" in m for m in done), done
    assert "ETA" in done[0] and "4/4 done, 4 ok" in done[-1]
    assert any(m.startswith("progress: ") for m in logs)        # the heartbeat while nothing finishes


def test_dashboard_line_gives_the_link_or_how_to_get_it():
    class Fake:
        dashboard_link = "http://127.0.0.1:8787/status"

        def __init__(self, services):
            self.services = services

        def scheduler_info(self):
            return {"services": self.services}

    assert gexec.dashboard_line(Fake({"dashboard": 8787})).startswith("Dask dashboard: http://127.0.0.1:8787/status")
    line = gexec.dashboard_line(Fake({}))
    assert line.startswith("Dask dashboard: ") and ("bokeh" in line or "off" in line)


def test_retry_failed_recomputes_the_failed_runs_and_counts_their_attempts(client, fake_dir, tmp_path):
    store = tmp_path / "r.zarr"
    ov = ["grid=smoke", f"store={store}"]
    first = Sweep(ov + [RUNNER + "raise_on_p90"]).run(client=client)
    assert first.counts["failed"] == 2 and first.counts["ok"] == 2
    logs = []
    again = Sweep(ov + [RUNNER + "fake_simulate"]).run(client=client, log=logs.append)
    assert again.stored == 0 and again.kept_failed == 2
    assert any("2 failed (--retry-failed recomputes them)" in m for m in logs), logs
    retried = Sweep(ov + [RUNNER + "fake_simulate"], retry_failed=True).run(client=client, log=logs.append)
    assert retried.stored == 2 and retried.retried_failed == 2 and retried.counts["ok"] == 2
    ds = open_store(store)
    assert list(ds["status"].values) == ["ok"] * 4
    p90 = ds["condition"].values == "p90"
    assert ds["attempts"].values[p90].tolist() == [2, 2] and ds["attempts"].values[~p90].tolist() == [1, 1]


def test_a_start_by_a_killed_client_counts_as_an_attempt(client, fake_dir, tmp_path):
    from ristretto_grid.grid.store import note_attempt

    store = tmp_path / "a.zarr"
    ov = ["grid=smoke", RUNNER + "fake_simulate", f"store={store}"]
    sw = Sweep(ov)
    from ristretto_grid.grid.provenance import provenance

    st = Store.create(store, sw.plan, provenance(), "test")
    note_attempt(st, 0, 1)            # started by a client that was then killed, never stored
    sw.run(client=client)
    assert open_store(store)["attempts"].values.tolist() == [2, 1, 1, 1]


def test_ctrl_c_of_a_sweep_prints_one_line_saying_what_is_stored(tmp_path):
    # the whole process group gets SIGINT, as from a terminal; progress lines in a non-TTY log
    store = tmp_path / "c.zarr"
    env = dict(os.environ, RISTRETTO_FAKE_SLEEP_S="1.5", RISTRETTO_FAKE_DIR=str(tmp_path / "fake"))
    cmd = [sys.executable, "-m", "ristretto_grid.cli", "sweep", "grid=smoke", "seed=1,2",
           RUNNER + "fake_simulate", f"store={store}", "cluster.n_workers=2"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    err = []
    try:
        for line in proc.stderr:
            err.append(line)
            if line.startswith("[1/8]"):
                break
        os.killpg(proc.pid, signal.SIGINT)
        rest, _ = proc.communicate(timeout=60)[1], None
        err.append(rest)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    text = "".join(err)
    assert proc.returncode == 130, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    last = text.strip().splitlines()[-1]
    assert last.startswith("ristretto-grid: interrupted: ") and "of the 8 runs are stored in" in last, text
    assert "run the same command again" in last and len(text.strip().splitlines()) <= 6, text
    assert any(ln.startswith("Dask dashboard: ") for ln in text.splitlines())


def test_a_run_over_the_memory_limit_is_stored_failed_and_the_worker_takes_the_next_run(fake_dir, tmp_path,
                                                                                          monkeypatch):
    """cluster.memory_limit bounds each run's process (the child of the worker, where the
    simulation lives): the p10 runs grow to 2 GiB, over the 300 MB limit, and are killed and
    stored failed ("memory limit"), not retried; the single worker is not restarted and
    computes the p90 runs after them."""
    monkeypatch.setenv("RISTRETTO_FAKE_ALLOC_MB", "2048")
    store = tmp_path / "m.zarr"
    t0 = time.time()
    res = Sweep(["grid=smoke", RUNNER + "allocate_on_p10", "cluster.memory_limit=300MB", "cluster.n_workers=1",
                 f"store={store}"]).run()
    assert time.time() - t0 < 60
    assert res.stored == 4 and res.retries == 0 and res.counts["failed"] == 2 and res.counts["ok"] == 2, res
    ds = open_store(store)
    cond = list(ds["condition"].values)
    for i, c in enumerate(cond):
        if c == "p10":
            assert ds["status"].values[i] == "failed"
            reason = str(ds["reason"].values[i])
            assert reason.startswith("memory limit: the run process used "), reason
            used_mib = float(reason.split("used ")[1].split(" MiB")[0])
            # killed soon after crossing 286 MiB (300 MB): well before the 2 GiB it asked for
            assert 286 < used_mib < 1024, reason
            assert "cluster.memory_limit=300MB (286 MiB)" in reason
            assert ds["attempts"].values[i] == 1
        else:
            assert ds["status"].values[i] == "ok"
    # one worker address for all four runs: never restarted (a restarted worker gets a new port)
    assert len(set(ds["worker"].values)) == 1, ds["worker"].values
    assert markers(fake_dir) == {p: 1 for p in ds["run"].values}     # each run started once


def test_the_memory_message_shows_the_used_amount_above_the_limit():
    """A process just over its limit reads as more than the limit (used rounded up, limit down),
    whatever the limit's fraction of a MiB: never "used 286 MiB, over ... (286 MiB)"."""
    from ristretto_grid.grid.isolation import _fmt_mb

    mib = float(2**20)
    for limit in (300e6, 286.6 * mib, 512 * mib):
        used, shown = int(_fmt_mb(limit + 1, "up").split()[0]), int(_fmt_mb(limit, "down").split()[0])
        assert used > shown, (limit, used, shown)
    assert _fmt_mb(300e6) == "286 MiB" and _fmt_mb(286.6 * mib) == "287 MiB"


def test_memory_limit_values_parse_or_fail_before_anything_runs():
    from ristretto_grid.config import ConfigError

    assert gexec.parse_memory_limit("2GB") == 2_000_000_000
    assert gexec.parse_memory_limit("512MiB") == 512 * 2**20
    assert gexec.parse_memory_limit("auto", worker_limit=123_000) == 123_000
    assert gexec.parse_memory_limit("auto") is None and gexec.parse_memory_limit("none") is None
    assert gexec.parse_memory_limit(None) is None and gexec.parse_memory_limit(0) is None
    assert 0 < gexec.parse_memory_limit(0.25) < gexec._total_memory() / 3
    with pytest.raises(ConfigError, match="cluster.memory_limit='lots'"):
        Sweep(["grid=smoke", RUNNER + "fake_simulate", "cluster.memory_limit=lots"])


# --------------------------------------------------------------------------- store faults
def test_a_damaged_stored_run_is_recomputed_by_the_next_sweep(client, fake_dir, tmp_path, monkeypatch):
    # overwrite 8 bytes of rho_star_mean's chunk of ok runs
    store = tmp_path / "d.zarr"
    ov = ["grid=smoke", "seed=1,2", RUNNER + "fake_simulate", f"store={store}"]
    sw = Sweep(ov)
    Store.create(store, sw.plan, __import__("ristretto_grid.grid.provenance", fromlist=["x"]).provenance(),
                 run_chunk=2)
    assert Sweep(ov).run(client=client).counts["ok"] == 8
    before = open_store(store)["rho_star"].values.copy()
    shard = next(p for p in (store / "rho_star_mean" / "c").rglob("*") if p.is_file())
    with open(shard, "r+b") as f:       # the first chunk: runs 0 and 1
        f.write(b"\x00" * 8)
    damaged = sorted(Store.open(store, mode="r").verify().damaged)
    assert damaged == [0, 1]
    ids = Store.open(store, mode="r").run_ids
    monkeypatch.setenv("RISTRETTO_FAKE_DIR", str(tmp_path / "fake2"))
    logs = []
    res = Sweep(ov).run(client=client, log=logs.append)
    assert res.damaged == 2 and res.stored == 2 and res.already_done == 6
    assert any("failed their integrity check" in m for m in logs)
    assert markers(tmp_path / "fake2") == {ids[0]: 1, ids[1]: 1}
    assert Store.open(store, mode="r").verify().damaged == {}
    ds = open_store(store)
    assert list(ds["status"].values) == ["ok"] * 8
    np.testing.assert_array_equal(ds["rho_star"].values, before)


def _enospc_writes(monkeypatch, fail_on):
    import errno

    calls = {"n": 0}
    orig = Store.write_runs

    def write_runs(self, items):
        calls["n"] += 1
        if calls["n"] in fail_on:
            raise OSError(errno.ENOSPC, "No space left on device")
        return orig(self, items)

    monkeypatch.setattr(Store, "write_runs", write_runs)
    return calls


def test_a_transient_write_error_stops_the_sweep_and_the_runs_resume(client, fake_dir, tmp_path, monkeypatch):
    # injected ENOSPC in the write path: not done, never failed; resumed
    from ristretto_grid.grid import sweeper as gsweep

    store = tmp_path / "e.zarr"
    ov = ["grid=smoke", "seed=1,2,3", RUNNER + "fake_simulate", f"store={store}"]
    monkeypatch.setattr(gsweep, "BATCH_RUNS", 2)
    _enospc_writes(monkeypatch, fail_on={2})
    with pytest.raises(gsweep.StoreWriteError, match="No space left on device .ENOSPC.") as err:
        Sweep(ov).run(client=client)
    assert "run the same command again" in str(err.value) and err.value.not_written >= 1
    assert not lock_path(store).exists()
    st = Store.open(store, mode="r").statuses()
    assert "failed" not in st and 1 <= st.count("ok") < 12
    monkeypatch.undo()
    res = Sweep(ov).run(client=client)
    assert res.counts == {"ok": 12 - st.count("ok"), "diverged": 0, "failed": 0}
    assert list(open_store(store)["status"].values) == ["ok"] * 12
    assert Store.open(store, mode="r").verify().damaged == {}


def _tmpfs(path, size):
    path.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    out = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                         capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {out.stderr.strip()}")


def test_a_full_file_system_stops_the_sweep_with_one_message_and_resumes(client, join_client, fake_dir, tmp_path):
    # the same on a real 2 MiB tmpfs that fills up
    mnt = tmp_path / "mnt"
    _tmpfs(mnt, "2m")
    try:
        store = mnt / "f.zarr"
        ov = ["grid=smoke", "seed=1,2,3", RUNNER + "fake_simulate", f"store={store}", "cluster=address",
              f"cluster.address={client.scheduler.address}", "--no-progress"]
        filler = mnt / "filler"
        cli = [sys.executable, "-m", "ristretto_grid.cli", "sweep", *ov[:-1], *join_client()[2:],
               "--no-progress"]
        env = dict(os.environ, PYTHONPATH=str(Path(__file__).parents[1]))
        # the store is created, then the disk is full before the first batch is written
        from ristretto_grid.grid.provenance import provenance
        Store.create(store, Sweep(ov[:-3]).plan, provenance())
        with open(filler, "wb") as f:
            try:
                while True:
                    f.write(b"\0" * 65536)
                    f.flush()
            except OSError:
                pass
        out = subprocess.run(cli, env=env, capture_output=True, text=True, timeout=300)
        assert out.returncode == 4, out.stderr[-3000:]
        msg = [ln for ln in out.stderr.splitlines() if "ristretto-grid:" in ln]
        assert len(msg) == 1 and "No space left on device" in msg[0], out.stderr[-3000:]
        assert "Traceback" not in out.stderr
        assert not lock_path(store).exists()            # no empty lock left behind
        st = Store.open(store, mode="r").statuses()
        assert "failed" not in st and st.count("ok") < 12
        filler.unlink()                                  # space freed: the same command resumes
        out = subprocess.run(cli, env=env, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0, out.stderr[-3000:]
        assert list(open_store(store)["status"].values) == ["ok"] * 12
        assert Store.open(store, mode="r").verify().damaged == {}
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
