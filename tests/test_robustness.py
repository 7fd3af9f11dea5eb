"""A run's identity free of its environment, interpolation and path errors in one line, runs
that could not fit in memory refused before they allocate, a store that goes read-only in
mid-sweep, and a run process whose worker is gone."""
from __future__ import annotations

import errno
import multiprocessing as mp
import os
import subprocess
import time
from pathlib import Path

import pytest

from ristretto_grid import cli
from ristretto_grid import config as rconfig
from ristretto_grid.config import ConfigError, compose, run_id, to_plain
from ristretto_grid.grid import isolation
from ristretto_grid.grid import lock as glock
from ristretto_grid.grid import sweeper as gsweep
from ristretto_grid.grid.expand import expand
from ristretto_grid.grid.lock import lock_path
from ristretto_grid.grid.store import Store, open_store
from ristretto_grid.grid.sweeper import StoreWriteError, Sweep

RUNNER = "cluster.runner=ristretto_grid.grid.testing:"


def _run(argv, capsys):
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------- interpolations
ENVIRONMENT = {
    "xao.name=${oc.env:HOME}": "oc.env reads an environment variable",
    "airmass=${oc.env:HOME}": "oc.env reads an environment variable",
    "seed=${oc.env:NOPE}": "oc.env reads an environment variable",
    "xao.name=${now:%H%M%S}": "now reads the clock",
    "xao.name=${hydra:runtime.cwd}": "hydra reads Hydra's runtime state",
    "xao.name=${python_version:}": "python_version reads the Python version",
    "xao.name=run-${oc.env:HOME}": "oc.env reads",
    "piaan.wavelengths_m=[620e-9,${oc.env:W}]": "oc.env reads",
}


@pytest.mark.parametrize("override", sorted(ENVIRONMENT))
def test_environment_dependent_resolvers_are_refused_in_one_line(override, capsys):
    with pytest.raises(ConfigError, match=ENVIRONMENT[override]):
        compose([override])
    for argv in (["simulate", "--cfg"], ["bench", "--cfg"], ["fourier", "--cfg"],
                 ["sweep", "--cfg", "grid=smoke"]):
        rc, out, err = _run([*argv, override], capsys)
        assert rc == 2 and err.count("\n") == 1 and "run id depend on" in err, (argv, err)
        assert "/root" not in err and str(Path.home()) not in err.replace("${oc.env:HOME}", "")


def test_a_swept_environment_value_is_refused_too(capsys):
    # a sweep's items reach the points escaped ("$\{oc.env\:HOME\}"): checked as parsed
    for ov in ("xao.name=${oc.env:HOME},b", "xao.gain=1.0,${now:%S}", "seed=${oc.env:NOPE},2"):
        with pytest.raises(ConfigError, match="would make the run id depend"):
            expand(["grid=smoke", ov])


def test_an_environment_resolver_in_a_grid_file_is_refused(tmp_path, monkeypatch):
    import shutil

    conf = tmp_path / "conf"
    shutil.copytree(rconfig.conf_dir(), conf)
    (conf / "grid" / "envgrid.yaml").write_text(
        "name: envgrid\naxes:\n  - xao.name: ['${oc.env:HOME}', b]\noverrides: []\n")
    monkeypatch.setenv("RISTRETTO_CONF", str(conf))
    with pytest.raises(ConfigError, match=r"grid\.axes\[0\]\.xao\.name\[0\]=\$\{oc\.env:HOME\}: the resolver oc\.env"):
        expand(["grid=envgrid"])


def test_a_plain_config_holding_an_interpolation_is_refused():
    # a plain "${...}" string becomes an interpolation again when the config is structured
    plain = to_plain(compose([]))
    plain["xao"]["name"] = "${oc.env:HOME}"
    with pytest.raises(ConfigError, match="oc.env reads an environment variable"):
        rconfig.resolve(plain)


def test_execution_settings_may_read_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("RG_SCRATCH", str(tmp_path))
    cfg = compose(["store=${oc.env:RG_SCRATCH}/s.zarr", "cluster.cache_dir=${oc.env:RG_SCRATCH}/cache"])
    plain = to_plain(cfg)
    assert plain["store"] == f"{tmp_path}/s.zarr" and plain["cluster"]["cache_dir"] == f"{tmp_path}/cache"
    assert run_id(plain) == run_id(compose([]))


def test_pure_resolvers_and_references_between_keys_resolve_to_the_value_written():
    assert run_id(compose(["airmass=${oc.decode:'1.5'}"])) == run_id(compose(["airmass=1.5"]))
    assert run_id(compose(["xao.bwfs.gain=${xao.gain}"])) == run_id(compose(["xao.bwfs.gain=1.0"]))
    assert rconfig.impure_resolvers("${oc.decode:${oc.env:X}}") == ["oc.env"]
    assert rconfig.impure_resolvers("${xao.rate_hz} and \\${oc.env:X}") == []


def test_a_sweep_resolves_a_reference_against_each_points_own_values():
    plan = expand(["grid=smoke", "condition=p10", "xao.delay_frames=1", "xao.gain=0.5,0.8",
                   "xao.bwfs.gain=${xao.gain}"])
    assert [p.config["xao"]["bwfs"]["gain"] for p in plan.points] == [0.5, 0.8]
    for p in plan.points:
        assert p.run_id == run_id(compose([*p.overrides]))


BROKEN = {
    "xao.gain=${xao.gain}": "xao.gain=${xao.gain}: cannot resolve the interpolation: Recursive interpolation",
    "xao.gain=${xao.nope}": "xao.gain=${xao.nope}: cannot resolve the interpolation: Interpolation key 'xao.nope' not found",
    "xao.gain=${xao.name}": "xao.gain=${xao.name}: cannot resolve the interpolation: While dereferencing",
    "xao.gain=${xao.rate_hz": "mismatched input",
}


@pytest.mark.parametrize("override", sorted(BROKEN))
def test_an_interpolation_that_does_not_resolve_is_one_line_exit_2(override, capsys):
    with pytest.raises(ConfigError) as exc:
        compose([override])
    assert BROKEN[override] in str(exc.value)
    for argv in (["simulate", "--cfg"], ["bench", "--cfg"], ["fourier", "--cfg"],
                 ["sweep", "--cfg", "grid=smoke"]):
        rc, out, err = _run([*argv, override], capsys)
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, (argv, err)


def test_budget_says_an_interpolation_error_in_one_line(capsys, monkeypatch):
    monkeypatch.setattr(gsweep.Sweep, "run", lambda *a, **k: pytest.fail("work started"))
    for override in ("xao.name=${oc.env:HOME}", "xao.gain=${xao.gain}", "seed=${oc.env:NOPE}"):
        rc, out, err = _run(["budget", override], capsys)
        assert rc == 2 and err.count("\n") == 1 and "Traceback" not in err, (override, err)


def test_the_run_ids_of_existing_configs_do_not_change():
    # pinned: the store and the nightly baseline are keyed by them
    assert run_id(compose([])) == "9854de0b344c3fa3"
    assert run_id(compose(["duration_s=0.05"])) == "8605ec6d82fb33db"
    ids = [p.run_id for p in expand(["grid=smoke"]).points]
    assert ids == ["0d8f35f046ce07a5", "500c500854afc219", "4d373365b173c024", "9d3d2ee6c6c2c7b9"]
    # the ids of the earlier defaults come back with those defaults set: the HODM's rim actuators
    # (dm.hodm_min_illumination 0.3) and the R-WFS gate (0.68, and 0 before it) are the only changes
    prev = ["dm.hodm_min_illumination=0.3", "xao.rwfs_min_optical_gain=0.68"]
    assert run_id(compose(prev)) == "60fd9c080ff4e7e5"
    assert run_id(compose(["duration_s=0.05", *prev])) == "eacf27dc79a50e9d"
    ids = [p.run_id for p in expand(["grid=smoke", *prev]).points]
    assert ids == ["f31abe243275c740", "4a5d808e9b9212ce", "1e1e5a2f19629877", "78b52e93b2814b58"]
    old = ["dm.hodm_min_illumination=0.3", "xao.rwfs_min_optical_gain=0.0"]
    assert run_id(compose(old)) == "92fc2b03d70cd68f"
    assert run_id(compose(["duration_s=0.05", *old])) == "3c4004f3b593e3bd"
    ids = [p.run_id for p in expand(["grid=smoke", *old]).points]
    assert ids == ["6da2ac49a8ae8652", "8397b22f1699a8aa", "b531bd21c2cf34d7", "daf84cd47019c133"]


# --------------------------------------------------------------------------- non-ASCII values
def test_an_unquoted_non_ascii_value_says_how_to_quote_it_and_the_quoted_form_works(capsys):
    for argv in (["simulate", "--cfg"], ["sweep", "--cfg", "grid=smoke"]):
        rc, out, err = _run([*argv, "store=/tmp/é.zarr"], capsys)
        assert rc == 2 and err.count("\n") == 1, err
        assert "write store='/tmp/é.zarr' (in a shell: \"store='/tmp/é.zarr'\")" in err
    assert to_plain(compose(["store='/tmp/é.zarr'"]))["store"] == "/tmp/é.zarr"
    assert expand(["grid=smoke", "store='/tmp/é.zarr'"]).store == "/tmp/é.zarr"
    assert to_plain(compose(["xao.name='sür'"]))["xao"]["name"] == "sür"


# --------------------------------------------------------------------------- memory
def test_a_run_that_cannot_fit_in_memory_is_refused_before_it_allocates(capsys, monkeypatch):
    import ristretto_grid.simulate as sim

    monkeypatch.setattr(sim, "simulate", lambda *a, **k: pytest.fail("work started"))
    with pytest.raises(ConfigError, match=r"fidelity\.pupil_px=9600, fidelity\.n_modes=1000: a run needs "
                                          r"about [0-9.]+ TB of memory \(modal basis"):
        compose(["fidelity.pupil_px=9600"])
    for argv in (["simulate"], ["bench"], ["fourier"], ["sweep", "grid=smoke"], ["budget"]):
        rc, out, err = _run([*argv, "fidelity.pupil_px=9600"], capsys)
        assert rc == 2 and err.count("\n") == 1 and "fidelity.pupil_px=9600" in err, (argv, err)


def test_quick_and_paper_fit_on_a_24_GB_machine(monkeypatch):
    monkeypatch.setattr(rconfig, "machine_memory_bytes", lambda: 24e9)
    for fid in ("quick", "paper"):
        compose([f"fidelity={fid}"])
        expand(["grid=paper60", f"fidelity={fid}"])
        need = sum(rconfig.memory_estimate(compose([f"fidelity={fid}"])).values())
        assert 0.5e9 < need < 2e9
    with pytest.raises(ConfigError, match="more than the 24 GB of this machine"):
        compose(["fidelity.pupil_px=960"])


def test_on_slurm_the_memory_check_reads_the_jobs_memory_not_this_hosts(monkeypatch):
    """The runs of cluster=slurm execute in jobs of cluster.slurm.memory: that is what a run
    must fit in, whatever the submitting host has."""
    monkeypatch.setattr(rconfig, "machine_memory_bytes", lambda: 4e12)
    with pytest.raises(ConfigError, match=r"a SLURM job \(cluster\.slurm\.memory=1GB\)"):
        compose(["fidelity=paper", "cluster=slurm", "cluster.slurm.memory=1GB"])
    compose(["fidelity=paper", "cluster=slurm", "cluster.slurm.memory=16GB"])
    monkeypatch.setattr(rconfig, "machine_memory_bytes", lambda: 1e9)   # a small login node
    compose(["fidelity=paper", "cluster=slurm", "cluster.slurm.memory=16GB"])


def test_the_memory_estimate_matches_the_measured_peaks():
    # peak RSS of `simulate` measured with /usr/bin/time -v, calibration from an empty cache
    measured = {("duration_s=0.05",): 762e6, ("fidelity=paper", "duration_s=0.05"): 1051e6,
                ("fidelity.pupil_px=192", "duration_s=0.02"): 1485e6}
    for ov, rss in measured.items():
        need = sum(rconfig.memory_estimate(compose(list(ov))).values())
        assert rss / 2 < need < 2 * rss, (ov, need)
    fourier = sum(rconfig.memory_estimate(compose([]), model="fourier").values())
    assert 319e6 / 2 < fourier < 2 * 319e6


def test_an_explicit_memory_limit_is_the_bound(monkeypatch):
    monkeypatch.setattr(rconfig, "machine_memory_bytes", lambda: 24e9)
    with pytest.raises(ConfigError, match="more than the 500 MB of cluster.memory_limit=500MB"):
        compose(["cluster.memory_limit=500MB"])
    with pytest.raises(ConfigError, match=r"cluster.memory_limit=0.01"):
        compose(["cluster.memory_limit=0.01"])
    for ok in ("auto", "none", "4GB", "0.5"):
        compose([f"cluster.memory_limit={ok}"])
    # another runner's memory is its own: not estimated
    compose(["cluster.memory_limit=500MB", RUNNER + "fake_simulate"])


def test_the_fourier_command_estimates_the_fourier_model(monkeypatch, capsys):
    monkeypatch.setattr(rconfig, "machine_memory_bytes", lambda: 24e9)
    with pytest.raises(ConfigError, match="modal basis"):
        compose(["fidelity.pupil_px=960"])
    with rconfig.running_model("fourier"):
        compose(["fidelity.pupil_px=960"])
    compose(["fidelity.pupil_px=960", "model=fourier"])
    rc, out, err = _run(["fourier", "--cfg", "fidelity.pupil_px=960"], capsys)
    assert rc == 0 and "# run_id" in out


# --------------------------------------------------------------------------- a store gone read-only
def _as_if_exited(store: Path) -> None:
    """Make the lock of this process look like that of a sweep process that has exited."""
    import json

    dead = subprocess.Popen(["true"])
    dead.wait()
    info = json.loads(lock_path(store).read_text())
    info.update(pid=dead.pid, proc_start=None)
    lock_path(store).write_text(json.dumps(info))


def _fail_writes_after(monkeypatch, n_ok: int, code: int = errno.EROFS, lock_too: bool = True):
    """Store.write_runs raises OSError(code) after ``n_ok`` calls; with ``lock_too`` so does
    removing the lock file (as on a file system gone read-only)."""
    calls = {"n": 0}
    orig = Store.write_runs

    def write_runs(self, items):
        calls["n"] += 1
        if calls["n"] > n_ok:
            raise OSError(code, os.strerror(code))
        return orig(self, items)

    monkeypatch.setattr(Store, "write_runs", write_runs)
    if lock_too:
        real_unlink = os.unlink

        def unlink(path, *a, **k):
            if str(path).endswith(".lock"):
                raise OSError(code, os.strerror(code), str(path))
            return real_unlink(path, *a, **k)

        monkeypatch.setattr(os, "unlink", unlink)
    return calls


@pytest.mark.parametrize("code", [errno.EROFS, errno.EACCES, errno.EPERM, errno.EDQUOT])
def test_a_store_that_cannot_be_written_in_mid_sweep_keeps_its_runs(code, client, fake_dir, tmp_path,
                                                                     monkeypatch):
    store = tmp_path / "r.zarr"
    ov = ["grid=smoke", "seed=1,2,3", RUNNER + "fake_simulate", f"store={store}"]
    monkeypatch.setattr(gsweep, "BATCH_RUNS", 2)
    _fail_writes_after(monkeypatch, 2, code)
    with pytest.raises(StoreWriteError) as err:
        Sweep(ov).run(client=client)
    msg = str(err.value)
    assert f"({errno.errorcode[code]})" in msg and "\n" not in msg and "run the same command again" in msg
    assert "could not remove the lock" in msg and "the next sweep on this host takes it over" in msg
    monkeypatch.undo()
    assert lock_path(store).exists()               # left behind, stale once its sweep has exited:
    _as_if_exited(store)                           # taken over below
    st = Store.open(store, mode="r").statuses()
    kept = st.count("ok")
    assert 1 <= kept < 12 and "failed" not in st
    logs = []
    res = Sweep(ov).run(client=client, log=logs.append)
    assert any("took over the stale lock" in m for m in logs)
    assert res.already_done == kept and res.counts["ok"] == 12 - kept
    assert list(open_store(store)["status"].values) == ["ok"] * 12
    assert not lock_path(store).exists()


def test_a_failed_attempt_count_stops_the_sweep_as_a_failed_write(client, fake_dir, tmp_path, monkeypatch):
    store = tmp_path / "a.zarr"
    ov = ["grid=smoke", "seed=1,2", RUNNER + "fake_simulate", f"store={store}"]
    calls = {"n": 0}
    orig = gsweep.note_attempt

    def note_attempt(*a):
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError(errno.EROFS, "Read-only file system")
        return orig(*a)

    monkeypatch.setattr(gsweep, "note_attempt", note_attempt)
    with pytest.raises(StoreWriteError, match=r"Read-only file system \(EROFS\)"):
        Sweep(ov).run(client=client)
    assert not lock_path(store).exists()
    assert "failed" not in Store.open(store, mode="r").statuses()


def test_the_cli_says_a_store_gone_read_only_in_one_line_exit_4(join_client, fake_dir, tmp_path, monkeypatch,
                                                                 capsys):
    store = tmp_path / "c.zarr"
    monkeypatch.setattr(gsweep, "BATCH_RUNS", 2)
    _fail_writes_after(monkeypatch, 1)
    rc, out, err = _run(["sweep", "grid=smoke", "seed=1,2", RUNNER + "fake_simulate", f"store={store}",
                         *join_client(), "--no-progress"],
                        capsys)
    msg = [ln for ln in err.splitlines() if ln.startswith("ristretto-grid:")]
    assert rc == 4 and len(msg) == 1 and "Read-only file system (EROFS)" in msg[0], err
    assert "could not remove the lock" in msg[0] and "Traceback" not in err


def test_a_file_system_remounted_read_only_in_mid_sweep(client, fake_dir, tmp_path, monkeypatch):
    # a real read-only remount after two batches: every store write and the lock fail with EROFS
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    out = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {out.stderr.strip()}")
    try:
        store = mnt / "ro.zarr"
        ov = ["grid=smoke", "seed=1,2,3", RUNNER + "fake_simulate", f"store={store}"]
        monkeypatch.setattr(gsweep, "BATCH_RUNS", 2)
        calls = {"n": 0}
        orig = Store.write_runs

        def write_runs(self, items):
            calls["n"] += 1
            if calls["n"] == 3:
                subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
            return orig(self, items)

        monkeypatch.setattr(Store, "write_runs", write_runs)
        with pytest.raises(StoreWriteError) as err:
            Sweep(ov).run(client=client)
        assert "(EROFS)" in str(err.value) and "could not remove the lock" in str(err.value)
        monkeypatch.undo()
        st = Store.open(store, mode="r").statuses()
        kept = st.count("ok")
        assert 1 <= kept < 12 and "failed" not in st
        subprocess.run(["mount", "-o", "remount,rw", str(mnt)], check=True)
        _as_if_exited(store)
        res = Sweep(ov).run(client=client)
        assert res.already_done == kept and res.counts["ok"] == 12 - kept
        assert Store.open(store, mode="r").verify().damaged == {}
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_lock_that_cannot_be_removed_is_said_in_one_line(tmp_path, monkeypatch):
    store = tmp_path / "s.zarr"
    said = []
    lk = glock.StoreLock(store).acquire()
    _fail_writes_after(monkeypatch, 0)
    gsweep._release_lock(lk, said.append, None)          # the sweep itself went well: a warning
    assert said == [f"warning: could not remove the lock {lock_path(store)} (Read-only file system); it is "
                    "stale once this process has exited: the next sweep on this host takes it over"]
    lk = glock.StoreLock(tmp_path / "t.zarr")
    monkeypatch.undo()
    lk.acquire()
    _fail_writes_after(monkeypatch, 0)
    err = StoreWriteError(tmp_path / "t.zarr", OSError(errno.EROFS, "Read-only file system"))
    gsweep._release_lock(lk, said.append, err)           # in the message of the failed write
    assert len(said) == 1 and "\n" not in str(err)
    assert str(err).endswith("; could not remove the lock " + str(lock_path(tmp_path / "t.zarr")) +
                             " (Read-only file system); it is stale once this process has exited: the next "
                             "sweep on this host takes it over")


# --------------------------------------------------------------------------- an orphaned run process
def test_a_run_server_whose_worker_is_gone_exits_quietly(capfd):
    """The worker (here: this test) closes its end of the pipe while the run server runs a
    task; the server's reply then meets a broken pipe, and it exits with status 0 and
    nothing on stderr."""
    cfg = to_plain(compose(["grid=smoke", "duration_s=0.03"]))
    task = isolation.Task(kind="run", function="ristretto_grid.grid.testing:fake_simulate", config=cfg,
                          env={"RISTRETTO_FAKE_SLEEP_S": "1.0", "RISTRETTO_FAKE_DIR": ""})
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=True)
    proc = ctx.Process(target=isolation._server_main, args=(child,), daemon=True)
    proc.start()
    child.close()
    parent.send(task)
    time.sleep(0.2)
    parent.close()                       # the worker is gone
    proc.join(60)
    err = capfd.readouterr().err
    assert proc.exitcode == 0, err
    assert "Traceback" not in err and "BrokenPipeError" not in err
