"""Grid expansion, run identity, validation before any worker, the store lock, SLURM
cluster construction, grid differences: everything of the sweep that needs no Dask cluster."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ristretto_grid.config import ConfigError, compose, run_id, to_plain
from ristretto_grid.grid import executor as gexec
from ristretto_grid.grid.expand import expand
from ristretto_grid.grid.lock import StoreLock, StoreLocked, lock_path
from ristretto_grid.grid.provenance import provenance
from ristretto_grid.grid.store import Store
from ristretto_grid.grid.sweeper import GridMismatch, Sweep, default_store_path

FAKE = "cluster.runner=ristretto_grid.grid.testing:fake_simulate"


def test_paper60_is_the_spec_grid():
    plan = expand(["grid=paper60"])
    assert len(plan.points) == 60 and plan.duplicates == 0
    assert plan.cube_dims == ["condition", "airmass", "rate_hz", "delay_frames"]
    got = {(p.coords["condition"], p.coords["airmass"], p.coords["rate_hz"], p.coords["delay_frames"],
            p.coords["gain"]) for p in plan.points}
    # SPEC section 7: 5 conditions x 3 airmasses x 2 rates x (delay, gain) in {(1, 1.0), (2, 0.4)}
    want = {(c, a, r, d, g) for c in ("p10", "p25", "p50", "p75", "p90") for a in (1.0, 1.25, 2.0)
            for r in (2000.0, 4000.0) for d, g in ((1, 1.0), (2, 0.4))}
    assert got == want
    p10 = next(p for p in plan.points if p.coords["condition"] == "p10")
    assert p10.coords["seeing_arcsec"] == 0.52 and p10.coords["wind_mps"] == 5.2   # conf/condition/p10.yaml
    assert len({p.run_id for p in plan.points}) == 60
    assert len({p.instrument_id for p in plan.points}) == 1     # one calibration for the grid


def test_fast_composition_equals_hydra_compose():
    plan = expand(["grid=smoke", "seed=1,2", "xao=goal,baseline", "airmass=1.0,2.0"])
    for p in plan.points[::9]:
        assert p.config == to_plain(compose(p.overrides)), p.label
        assert p.run_id == run_id(compose(p.overrides))


def test_command_line_axes_replace_pin_and_add():
    plan = expand(["grid=paper60", "condition=p10,p50", "xao=goal,baseline"])
    # condition replaced in place, xao appended: 2 x 3 x 2 x 2 x 2
    assert plan.cube_dims == ["condition", "airmass", "rate_hz", "delay_frames", "xao"]
    assert len(plan.points) == 2 * 3 * 2 * 2 * 2
    assert {p.coords["xao"] for p in plan.points} == {"goal", "baseline"}
    seeds = expand(["grid=smoke", "seed=1,2,3"])
    assert seeds.cube_dims == ["condition", "delay_frames", "seed"] and len(seeds.points) == 12
    assert {p.coords["seed"] for p in seeds.points} == {1, 2, 3}
    pinned = expand(["grid=paper60", "airmass=2.0", "xao.gain=0.5"])
    # airmass pinned (axis gone); gain pinned inside the zipped (delay, gain) axis
    assert len(pinned.points) == 5 * 2 * 2
    assert {p.coords["airmass"] for p in pinned.points} == {2.0}
    assert {p.coords["gain"] for p in pinned.points} == {0.5}
    assert "airmass=2.0" in pinned.definition()["overrides"]
    extra = expand(["grid=smoke", "noise.enabled=true,false", "seed=range(1,3)"])
    assert len(extra.points) == 4 * 2 * 2 and "noise_enabled" in extra.cube_dims
    # identical physics reached two ways is one run
    dup = expand(["grid=smoke", "xao.rate_hz=4000.0,4000"])
    assert len(dup.points) == 4 and dup.duplicates == 4


def test_execution_settings_are_not_physics():
    a = expand(["grid=smoke", "cluster.n_workers=7", "store=/tmp/x.zarr"])
    b = expand(["grid=smoke"])
    assert [p.run_id for p in a.points] == [p.run_id for p in b.points]
    assert a.cluster["n_workers"] == 7 and a.store == "/tmp/x.zarr"
    with pytest.raises(ConfigError, match="cannot be swept"):
        expand(["grid=smoke,paper60"])


@pytest.mark.parametrize("bad, says", [
    ("condition.seeing_arcsec=-0.5", "seeing must be > 0"),
    ("airmass=0.8", "airmass must be >= 1"),
    ("xao.rwfs.type=shack_hartmann", "unknown WFS type"),
    ("xao.rat_hz=3000", "xao.rat_hz"),
    ("airmass=1.0,0.9", "airmass must be >= 1"),
    ("condition=p11", "condition/p11"),
    ("cluster.n_worker=2", "cluster.n_worker"),
    ("cluster.isolation=thread", "cluster.isolation"),
    ("cluster.runner=ristretto_grid.nothing:here", "cannot be imported"),
])
def test_bad_values_fail_before_any_worker_starts(bad, says, monkeypatch, tmp_path):
    started = []
    monkeypatch.setattr(gexec.Executor, "__enter__", lambda self: started.append(1) or self)
    with pytest.raises(ConfigError) as exc:
        Sweep(["grid=smoke", FAKE, bad, f"store={tmp_path / 's.zarr'}"]).run()
    assert says in str(exc.value)
    assert not started and not (tmp_path / "s.zarr").exists()


def test_cli_reports_bad_values_with_exit_code_2(tmp_path):
    env = dict(os.environ)
    out = subprocess.run([sys.executable, "-m", "ristretto_grid.cli", "sweep", "grid=smoke", FAKE,
                          "airmass=0.5", f"store={tmp_path / 's.zarr'}"],
                         capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 2
    assert "airmass=0.5: airmass must be >= 1" in out.stderr
    assert not (tmp_path / "s.zarr").exists()


def test_lock_refuses_a_live_sweep_and_takes_over_a_dead_one(tmp_path):
    store = tmp_path / "s.zarr"
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock_path(store).write_text(json.dumps({"pid": other.pid, "host": socket.gethostname(),
                                                "time": time.time(), "time_iso": "now", "command": "x"}))
        with pytest.raises(StoreLocked, match=f"pid {other.pid}"):
            StoreLock(store).acquire()
    finally:
        other.kill()
        other.wait()
    with StoreLock(store) as lk:                 # its process is dead: stale, taken over
        assert lk.taken_over["pid"] == other.pid
        assert json.loads(lock_path(store).read_text())["pid"] == os.getpid()
        with pytest.raises(StoreLocked):         # and now it is ours: a second sweep is refused
            StoreLock(store).acquire()
    assert not lock_path(store).exists()
    # a lock held from another host is never taken over automatically
    lock_path(store).write_text(json.dumps({"pid": 1, "host": "elsewhere", "time": 0}))
    with pytest.raises(StoreLocked, match="elsewhere"):
        StoreLock(store).acquire()


def test_an_empty_or_unreadable_lock_is_stale(tmp_path):
    # a 0-byte lock (created on a full file system) is stale, not a lock held for ever
    from ristretto_grid.grid import lock as glock

    store = tmp_path / "s.zarr"
    for content in (b"", b"{not json", b"\xff\xfe\x00", b"[1, 2]", b'{"pid": null, "host": null}'):
        lock_path(store).write_bytes(content)
        # a lock being taken right now is empty for a moment: not stale yet
        with pytest.raises(StoreLocked, match="lock file"):
            StoreLock(store).acquire()
        old = time.time() - 10 * glock.GRACE_S
        os.utime(lock_path(store), (old, old))
        assert glock.is_stale(glock.read_lock(store))
        with StoreLock(store) as lk:
            assert lk.taken_over["unreadable"]
            assert json.loads(lock_path(store).read_text())["pid"] == os.getpid()
        assert not lock_path(store).exists()


def test_a_lock_that_cannot_be_written_is_not_left_empty(tmp_path, monkeypatch):
    import errno

    store = tmp_path / "s.zarr"

    def full(fd):      # the data reach the disk at fsync: where a full disk says so
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        StoreLock(store).acquire()
    monkeypatch.undo()
    assert not lock_path(store).exists()


def test_concurrent_sweep_on_a_locked_store_is_refused(tmp_path, monkeypatch):
    started = []
    monkeypatch.setattr(gexec.Executor, "__enter__", lambda self: started.append(1) or self)
    store = tmp_path / "s.zarr"
    with StoreLock(store, command="first sweep"):
        with pytest.raises(StoreLocked, match="first sweep"):
            Sweep(["grid=smoke", FAKE, f"store={store}"]).run()
    assert not started


def test_different_grid_refused_with_what_differs(tmp_path, monkeypatch):
    from ristretto_grid.grid.testing import fake_record

    store = tmp_path / "s.zarr"
    plan = expand(["grid=smoke", f"store={store}"])
    st = Store.create(store, plan, provenance())
    for i, p in enumerate(plan.points):
        st.write_run(i, fake_record(p.config), {})
    with pytest.raises(GridMismatch) as exc:
        Sweep(["grid=smoke", FAKE, f"store={store}", "seed=1,2", "duration_s=0.05"]).run()
    msg = str(exc.value)
    assert "8 of the 8 runs asked for are not in it (it has 4 runs)" in msg
    assert "new axis seed [1, 2]" in msg
    assert "override duration_s: stored duration_s=0.03, now duration_s=0.05" in msg
    assert "--extend" in msg
    # same definition, different resolved configs (e.g. a changed default): says which key
    with pytest.raises(GridMismatch, match="resolved configs differ.*airmass: stored 1.0, now 1.1"):
        Sweep(["grid=smoke", FAKE, f"store={store}", "airmass=1.1"], plan=_relabel(
            expand(["grid=smoke", "airmass=1.1"]), plan)).run()
    # the same grid, or a subset of it, is a resume: nothing to compute, no cluster started
    started = []
    monkeypatch.setattr(gexec.Executor, "__enter__", lambda self: started.append(1) or self)
    for sub in ([], ["condition=p10"]):
        res = Sweep(["grid=smoke", FAKE, f"store={store}"] + sub).run()
        assert res.stored == 0 and res.already_done == res.planned > 0
    assert not started


def _relabel(new_plan, old_plan):
    """new_plan with old_plan's definition (as if a conf default had changed under it)."""
    new_plan.fixed = list(old_plan.fixed)
    new_plan.base = dict(old_plan.base)
    return new_plan


def test_default_store_name_and_resume_lookup(tmp_path):
    plan = expand(["grid=smoke"])
    p = default_store_path(plan, results_dir=tmp_path)
    assert p.parent == tmp_path and p.name.startswith("smoke-") and p.suffix == ".zarr"
    old = tmp_path / "smoke-2020-01-01.zarr"
    Store.create(old, plan, provenance())
    assert default_store_path(plan, results_dir=tmp_path) == old            # resume the old one
    bigger = expand(["grid=smoke", "seed=1,2"])
    assert default_store_path(bigger, results_dir=tmp_path).name != old.name
    assert default_store_path(bigger, extend=True, results_dir=tmp_path) == old
    assert str(default_store_path(expand(["grid=smoke", "store=/x/y.zarr"]))) == "/x/y.zarr"


def test_slurm_cluster_and_job_script_are_built(monkeypatch):
    monkeypatch.setenv("RISTRETTO_CACHE", "/shared/cache")
    cfg = to_plain(compose(["cluster=slurm", "cluster.slurm.queue=normal", "cluster.slurm.account=rist",
                            "cluster.slurm.walltime=02:00:00", "cluster.n_workers=30"]))["cluster"]
    gexec.check_cluster(cfg)
    cluster = gexec.slurm_cluster(cfg, gexec.task_env(cfg))
    try:
        script = cluster.job_script()
    finally:
        cluster.close()
    assert "#SBATCH -p normal" in script and "#SBATCH -A rist" in script
    assert "#SBATCH -t 02:00:00" in script and "#SBATCH --cpus-per-task=1" in script
    assert "export RISTRETTO_CACHE=/shared/cache" in script
    assert "--nthreads 1" in script and "--nanny" in script    # one single-threaded worker per job


def test_address_cluster_needs_an_address():
    cfg = to_plain(compose(["cluster=address"]))["cluster"]
    with pytest.raises(ConfigError, match="cluster.address=tcp://HOST:PORT"):
        gexec.check_cluster(cfg)


def test_task_env_shares_the_calibration_cache(monkeypatch):
    monkeypatch.delenv("RISTRETTO_CACHE", raising=False)
    monkeypatch.setenv("RISTRETTO_FAKE_X", "1")
    env = gexec.task_env({"kind": "local"})
    assert env["RISTRETTO_CACHE"].endswith("ristretto_grid") and env["RISTRETTO_FAKE_X"] == "1"
    assert gexec.task_env({"kind": "address", "cache_dir": "/shared/c"})["RISTRETTO_CACHE"] == "/shared/c"


# --------------------------------------------------------------------------- pinned internals
@pytest.mark.parametrize("value", [1, 1.5, 2.0, -3, "p50", "a b", [1.0, 2.0], ["x", "y z"], True, None])
def test_value_str_round_trips(value):
    # grid/expand.py uses Hydra's private Override._get_value_element_as_str: its text must
    # parse back (with Hydra's public parser) to the same value
    from ristretto_grid.grid.expand import _value_str, parse_overrides

    text = _value_str(value)
    (ov,) = parse_overrides([f"k={text}"])
    assert ov.value() == value and type(ov.value()) is type(value)
    assert _value_str(2.0) == "2.0" and _value_str([1.0, 2.0]) == "[1.0,2.0]" and _value_str("a b") == "a\\ b"


def test_release_fork_server_closes_the_alive_pipe():
    # executor._release_fork_server reaches into multiprocessing.forkserver: pin that in a
    # forkserver child the attribute exists, holds an fd, and is closed by it
    import multiprocessing as mp

    from ristretto_grid.grid import testing as gt

    ctx = mp.get_context("forkserver")
    recv, send = ctx.Pipe(duplex=False)
    p = ctx.Process(target=gt.probe_fork_server_release, args=(send,))
    p.start()
    send.close()
    before, released, after = recv.recv()
    p.join(30)
    assert isinstance(before, int) and before >= 0
    assert released is True and after is None


def test_allow_children_lets_a_daemon_start_a_child():
    # executor._allow_children flips multiprocessing's private daemon flag: pin that a daemonic
    # process is refused a child before, and can start one after
    import multiprocessing as mp

    from ristretto_grid.grid import testing as gt

    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    p = ctx.Process(target=gt.probe_daemon_children, args=(send,), daemon=True)
    p.start()
    send.close()
    refused, exitcode = recv.recv()
    p.join(60)
    assert "daemonic processes are not allowed to have children" in refused and exitcode == 0


# --------------------------------------------------------------------------- the run process
PROBE = '''import sys
from ristretto_grid.config import compose, to_plain
from ristretto_grid.grid.executor import Task, execute
if __name__ == "__main__":
    cfg = to_plain(compose(["duration_s=0.03"]))
    r = execute(Task("run", "ristretto_grid.grid.testing:fake_simulate", cfg, run_id="x", preload=sys.argv[1:]))
    print(r.outcome, "|", r.error)
'''


def _probe(tmp_path, cwd, preload, pythonpath=()):
    launch = tmp_path / "launch"
    launch.mkdir(exist_ok=True)
    (launch / "probe.py").write_text(PROBE)      # run as a script: its own folder, not cwd, is on its path
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(root), *map(str, pythonpath)]))
    env.pop("PYTHONSAFEPATH", None)
    out = subprocess.run([sys.executable, str(launch / "probe.py"), *preload], cwd=cwd, env=env,
                         capture_output=True, text=True, timeout=180)
    return out.stdout.strip().splitlines()[-1] if out.stdout.strip() else out.stderr


def test_an_inspect_py_in_the_working_directory_does_not_break_the_runs(tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    (work / "inspect.py").write_text("x = 1   # a user's helper named like a standard module\n")
    line = _probe(tmp_path, work, ["ristretto_grid.grid.executor", "ristretto_grid.grid.testing"])
    assert line == "returned |", line


def test_a_run_process_that_cannot_start_says_why(tmp_path):
    mods = tmp_path / "mods"
    mods.mkdir()
    (mods / "boom_mod.py").write_text("raise RuntimeError('boom at import')\n")
    line = _probe(tmp_path, tmp_path, ["ristretto_grid.grid.executor", "boom_mod"], pythonpath=[mods])
    assert line.startswith("raised | could not start the run process"), line
    assert "RuntimeError: boom at import" in line


def test_shadowing_files_are_found(tmp_path):
    from ristretto_grid.grid.executor import _shadowing_files

    (tmp_path / "inspect.py").write_text("")
    (tmp_path / "mine.py").write_text("")
    assert _shadowing_files(tmp_path) == ["inspect.py"]


def test_progress_eta_weights_the_runs_by_their_expected_cost():
    """The longest runs go first, so the ETA scales the elapsed time by the expected cost still
    to run, not by the run count: after the costliest of the paper60 runs it must not say
    59 x its time. The progress lines and the bar read the same estimate."""
    from ristretto_grid.grid.expand import expand
    from ristretto_grid.grid.sweeper import (SweepResult, _CostEta, _postfix, _ProgressLines, expected_cost,
                                             longest_first)

    order = longest_first(expand(["grid=paper60"]).points)
    costs = {p.run_id: expected_cost(p) for p in order}
    eta = _CostEta(len(order), costs)
    assert eta.eta_s(100.0) is None                     # nothing finished yet
    eta.finished(order[0].run_id)
    total = sum(costs.values())
    c0 = costs[order[0].run_id]
    assert eta.eta_s(100.0) == pytest.approx(100.0 * (total - c0) / c0)
    assert eta.eta_s(100.0) < 0.5 * 100.0 * 59          # the count-based ETA
    # the progress lines show it
    got = []
    lines = _ProgressLines(eta, got.append)
    lines.finished(SweepResult(Path("x"), 60), order[0], "ok", 100.0, 2, 0)
    assert got and "[1/60] ok" in got[0] and "ETA" in got[0]
    # and the bar's postfix
    class Bar:
        def set_postfix(self, post, refresh=False):
            self.post = post
    bar = Bar()
    _postfix(bar, SweepResult(Path("x"), 60), 2, 0, eta)
    assert "ETA" in bar.post
    # without costs: by count; after the last run: none
    plain = _CostEta(4)
    plain.finished("a")
    assert plain.eta_s(10.0) == pytest.approx(30.0)
    for r in "bcd":
        plain.finished(r)
    assert plain.eta_s(10.0) is None


def test_sweep_submits_the_longest_runs_first():
    """Longest-processing-time-first order (grid/sweeper.py): 4 kHz before 2 kHz, stronger
    turbulence (seeing x airmass^0.6) first, equal costs in grid order."""
    from ristretto_grid.grid.expand import expand
    from ristretto_grid.grid.sweeper import expected_cost, longest_first

    plan = expand(["grid=paper60"])
    order = longest_first(plan.points)
    assert sorted(p.run_id for p in order) == sorted(p.run_id for p in plan.points)
    costs = [expected_cost(p) for p in order]
    assert costs == sorted(costs, reverse=True)
    first, last = order[0].config, order[-1].config
    assert order[0].coords["condition"] == "p90"
    assert first["xao"]["rate_hz"] == 4000.0 and first["airmass"] == 2.0
    assert last["xao"]["rate_hz"] == 2000.0 and last["airmass"] == 1.0
    # a 4 kHz run costs twice the same 2 kHz run
    by = {(p.coords["condition"], p.coords["airmass"], p.coords["rate_hz"], p.coords["delay_frames"]): expected_cost(p)
          for p in plan.points}
    assert by[("p50", 1.0, 4000.0, 1)] == 2 * by[("p50", 1.0, 2000.0, 1)]
    # equal costs (the two delay settings) keep the grid order
    same = [p for p in order if p.coords["condition"] == "p90" and p.coords["airmass"] == 2.0
            and p.coords["rate_hz"] == 4000.0]
    assert [p.coords["delay_frames"] for p in same] == [1, 2]
