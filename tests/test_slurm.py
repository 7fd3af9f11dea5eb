"""cluster=slurm: a batch system that never starts workers fails the sweep quickly with one
message and exit status 4 (fake ``sbatch``es on PATH: missing, refusing, accepting jobs that
never start); and the real thing, ``ristretto-grid sweep grid=smoke cluster=slurm`` through a
single-node SLURM cluster started by ``pipelines/slurm_local`` (skipped with the reason where
slurm-wlm and munge cannot be installed)."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ristretto_grid.grid.store import open_store

ROOT = Path(__file__).resolve().parents[1]
FAKE = "cluster.runner=ristretto_grid.grid.testing:fake_simulate"


def _sweep(args, env, timeout=240):
    return subprocess.run([sys.executable, "-m", "ristretto_grid.cli", "sweep", *args, "--no-progress"],
                          capture_output=True, text=True, env=env, timeout=timeout)


def _fake_bin(tmp_path: Path, scripts: dict) -> dict:
    """An environment whose PATH has these scripts first and no other sbatch."""
    d = tmp_path / "bin"
    d.mkdir()
    for name, body in scripts.items():
        (d / name).write_text("#!/bin/sh\n" + body + "\n")
        (d / name).chmod(0o755)
    keep = [p for p in os.environ.get("PATH", "").split(os.pathsep)
            if p and not (Path(p) / "sbatch").exists()]
    if "sbatch" not in scripts:                     # git etc. still reachable, sbatch not
        for tool in ("git",):
            found = shutil.which(tool)
            if found and Path(found).parent.as_posix() not in keep:
                (d / tool).symlink_to(found)
    env = dict(os.environ, PATH=os.pathsep.join([str(d)] + keep))
    env.pop("SLURM_CONF", None)
    return env


def _one_message(proc) -> str:
    err = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(err) == 1, proc.stderr                          # no log flood, no traceback
    assert "Task exception was never retrieved" not in proc.stderr
    return err[0]


def test_no_sbatch_fails_at_once_with_exit_4(tmp_path):
    env = _fake_bin(tmp_path, {})
    t0 = time.time()
    p = _sweep(["grid=smoke", FAKE, "cluster=slurm", f"store={tmp_path / 's.zarr'}"], env)
    assert p.returncode == 4, (p.stdout, p.stderr)
    assert _one_message(p).startswith("ristretto-grid: cluster=slurm: `sbatch` is not on PATH")
    assert time.time() - t0 < 60


def test_sbatch_refusing_the_jobs_fails_with_its_message_and_exit_4(tmp_path):
    env = _fake_bin(tmp_path, {"sbatch": 'echo "sbatch: error: invalid partition specified: nope" >&2; exit 1',
                               "scancel": "exit 0"})
    p = _sweep(["grid=smoke", FAKE, "cluster=slurm", "cluster.slurm.queue=nope", "cluster.slurm.wait_s=60",
                f"store={tmp_path / 's.zarr'}"], env)
    assert p.returncode == 4, (p.stdout, p.stderr)
    msg = _one_message(p)
    assert msg.startswith("ristretto-grid: cluster=slurm: the batch system refused the worker jobs: "
                          "sbatch: error: invalid partition specified: nope"), msg


def test_jobs_that_never_start_fail_the_sweep_after_wait_s_and_are_cancelled(tmp_path):
    log = tmp_path / "scancel.log"
    env = _fake_bin(tmp_path, {"sbatch": 'echo "Submitted batch job 4242"',
                               "scancel": f'echo "$@" >> {log}',
                               "squeue": 'echo "4242 PENDING Priority"'})
    t0 = time.time()
    p = _sweep(["grid=smoke", FAKE, "cluster=slurm", "cluster.n_workers=2", "cluster.slurm.wait_s=5",
                f"store={tmp_path / 's.zarr'}"], env)
    elapsed = time.time() - t0
    assert p.returncode == 4, (p.stdout, p.stderr)
    msg = _one_message(p)
    assert "no worker joined within cluster.slurm.wait_s=5 s (2 of 2 jobs submitted: 4242, 4242; " \
           "4242 PENDING Priority); they were cancelled" in msg, msg
    assert elapsed < 5 + 45, elapsed                         # wait_s + start-up and cancelling
    assert log.read_text().split() == ["4242", "4242"]       # scancel of both jobs


# --------------------------------------------------------------------------- real SLURM
@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    if os.geteuid() != 0:
        pytest.skip("pipelines/slurm_local needs root (installs slurm-wlm and munge, runs slurmd)")
    d = tmp_path_factory.mktemp("slurm")
    env = dict(os.environ, SLURM_LOCAL_PORT="6917")
    try:
        r = subprocess.run([str(ROOT / "pipelines" / "slurm_local"), "start", str(d)], capture_output=True,
                           text=True, env=env, timeout=600)
    except subprocess.TimeoutExpired:
        r = None
    try:
        if r is None or r.returncode == 3:
            pytest.skip("slurm-wlm / munge cannot be installed here: " + (r.stderr.strip()[-300:] if r else
                                                                           "apt-get timed out"))
        assert r.returncode == 0, r.stderr + r.stdout
        assert r.stdout.strip() == f"export SLURM_CONF={d}/slurm.conf"
        yield dict(os.environ, SLURM_CONF=f"{d}/slurm.conf"), d
    finally:
        subprocess.run([str(ROOT / "pipelines" / "slurm_local"), "stop", str(d)], env=env, timeout=120,
                       capture_output=True)


@pytest.mark.timeout(600)
def test_smoke_sweep_through_a_real_single_node_slurm(slurm, tmp_path):
    env, d = slurm
    store = tmp_path / "slurm.zarr"
    logs = tmp_path / "joblogs"
    p = _sweep(["grid=smoke", "cluster=slurm", "cluster.n_workers=2", "cluster.slurm.memory=2GB",
                "cluster.slurm.walltime=00:20:00", "cluster.slurm.interface=lo", "cluster.slurm.wait_s=300",
                f"cluster.slurm.log_directory={logs}", f"store={store}"], env, timeout=540)
    assert p.returncode == 0, (p.stdout, p.stderr)
    ds = open_store(store)
    assert list(ds["status"].values) == ["ok"] * 4, ds["reason"].values
    assert np.isfinite(ds["rho_star"].values).all()
    # the runs ran in the SLURM jobs' workers (their logs are there), and the jobs are gone
    assert sorted(x.suffix for x in logs.iterdir()).count(".err") >= 1
    assert all(str(w).startswith("tcp://127.0.0.1:") for w in ds["worker"].values)
    ctl = (d / "log" / "slurmctld.log").read_text()
    assert "sched: Allocate JobId=" in ctl or "Allocate JobId=" in ctl
    q = subprocess.run(["squeue", "-h"], capture_output=True, text=True, env=env, timeout=30)
    assert q.stdout.strip() == "", q.stdout
    print(f"\nSLURM smoke sweep: {p.stdout.strip().splitlines()[-1]}")
