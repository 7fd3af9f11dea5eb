"""A multi-host Dask sweep under host failure, on this machine: four network namespaces
(a scheduler host, two worker hosts, the client) joined by veth links to a bridge, the
README's commands in them with TLS (``pipelines/tls_certs``, ``dask scheduler --tls-ca-file
... --tls-cert ... --tls-key ...``, ``dask worker tls://SCHED:8786 --nworkers 1 --nthreads 1
--tls-...``, ``ristretto-grid sweep ... cluster=address cluster.tls_...``), a real smoke grid
at quick fidelity, and SIGKILL of every process of one worker host while it computes a run. The
shared calibration cache is the client's (hard links) without its KL bases and B-WFS matrices,
so that the first run of each host builds those at the same time.

Checked: every run stored exactly once and ok; the runs in flight on the dead host computed
again on the other one; the store consistent (reopens, every run done, no lock left); the two
workers that built the same calibrations at the same time left one valid cache file per
artefact (no temporary files). Everything started is killed and the namespaces removed, also
on failure. Needs root and iproute2 (skipped with the reason otherwise).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List

import numpy as np
import pytest
from test_cluster_security import make_certs

from ristretto_grid.grid.lock import lock_path
from ristretto_grid.grid.store import Store, open_store

SUBNET = "10.77.0"
HOSTS = {"sched": 1, "wa": 2, "wb": 3, "client": 4}     # namespace role -> last address byte
PORT = 8786                                              # dask scheduler's default


def _sh(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), capture_output=True, text=True, check=check, timeout=30)


def _netns_unavailable() -> str:
    if os.geteuid() != 0:
        return "needs root to create network namespaces"
    if not shutil.which("ip"):
        return "iproute2 (`ip`) is not installed"
    probe = f"rgprobe{os.getpid()}"
    r = _sh("ip", "netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"cannot create a network namespace: {r.stderr.strip()}"
    _sh("ip", "netns", "del", probe, check=False)
    return ""


def _dask_cli() -> str:
    local = Path(sys.executable).parent / "dask"
    return str(local) if local.exists() else (shutil.which("dask") or "dask")


class Hosts:
    """Namespaces ``rg<pid>-<role>`` on a bridge in ``rg<pid>-sw``; processes started in them."""

    def __init__(self, logdir: Path) -> None:
        self.prefix = f"rg{os.getpid()}"
        self.logdir = logdir
        self.procs: List[subprocess.Popen] = []
        self.created: List[str] = []

    def ns(self, role: str) -> str:
        return f"{self.prefix}-{role}"

    def addr(self, role: str) -> str:
        return f"{SUBNET}.{HOSTS[role]}"

    def build(self) -> None:
        sw = self.ns("sw")
        _sh("ip", "netns", "add", sw)
        self.created.append(sw)
        _sh("ip", "-n", sw, "link", "add", "br0", "type", "bridge")
        _sh("ip", "-n", sw, "link", "set", "br0", "up")
        for role in HOSTS:
            ns = self.ns(role)
            _sh("ip", "netns", "add", ns)
            self.created.append(ns)
            peer = f"v-{role}"
            _sh("ip", "link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", peer, "netns", sw)
            _sh("ip", "-n", sw, "link", "set", peer, "master", "br0", "up")
            _sh("ip", "-n", ns, "addr", "add", f"{self.addr(role)}/24", "dev", "eth0")
            _sh("ip", "-n", ns, "link", "set", "eth0", "up")
            _sh("ip", "-n", ns, "link", "set", "lo", "up")

    def start(self, role: str, name: str, cmd: List[str], env: Dict[str, str]) -> subprocess.Popen:
        log = open(self.logdir / f"{name}.log", "w")
        p = subprocess.Popen(["ip", "netns", "exec", self.ns(role), *cmd], env=env, stdout=log,
                             stderr=subprocess.STDOUT, start_new_session=True)
        self.procs.append(p)
        return p

    def pids(self, role: str) -> List[int]:
        r = _sh("ip", "netns", "pids", self.ns(role), check=False)
        return [int(x) for x in r.stdout.split()]

    def kill_host(self, role: str) -> List[int]:
        """SIGKILL every process of a host (its namespace), until none is left."""
        killed: List[int] = []
        for _ in range(50):
            pids = self.pids(role)
            if not pids:
                return killed
            for pid in pids:
                try:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                except ProcessLookupError:
                    pass
            time.sleep(0.1)
        raise AssertionError(f"processes of {role} survive SIGKILL: {self.pids(role)}")

    def teardown(self) -> None:
        for role in HOSTS:
            if self.ns(role) in self.created:
                try:
                    self.kill_host(role)
                except Exception:
                    pass
        for p in self.procs:
            try:
                p.kill()
                p.wait(10)
            except Exception:
                pass
        for ns in reversed(self.created):
            _sh("ip", "netns", "del", ns, check=False)


@pytest.fixture
def hosts(tmp_path):
    why = _netns_unavailable()
    if why:
        pytest.skip(why)
    h = Hosts(tmp_path)
    try:
        h.build()
        yield h
    finally:
        h.teardown()
        left = [n for n in _sh("ip", "netns", "list").stdout.split() if n.startswith(h.prefix)]
        assert not left, f"namespaces left behind: {left}"


WATCH = r"""
import json, sys, time
from distributed import Client
from distributed.security import Security
certs = sys.argv[3]
sec = Security(tls_ca_file=certs + "/ca.pem", tls_client_cert=certs + "/client.pem",
               tls_client_key=certs + "/client.key", require_encryption=True)
c = Client(sys.argv[1], timeout="30s", security=sec)
t0 = time.time()
while time.time() - t0 < 240:
    keys = [str(k) for w, ks in c.processing().items() if w.startswith("tls://" + sys.argv[2] + ":")
            for k in ks if str(k).startswith("run-")]
    if keys:
        print(json.dumps(keys), flush=True)
        break
    time.sleep(0.05)
"""


def _wait_for(cond, timeout: float, what: str, logs: Path) -> None:
    t0 = time.time()
    while not cond():
        if time.time() - t0 > timeout:
            tails = "\n".join(f"--- {p.name}\n" + p.read_text()[-3000:] for p in sorted(logs.glob("*.log")))
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{tails}")
        time.sleep(0.2)


REBUILT = ("kl-", "calib-bwfs-")       # artefacts the two hosts build at the same time


def _shared_cache(dest: Path) -> Path:
    """The client's cache (hard links, else copies) minus the artefacts in REBUILT."""
    src = Path(os.environ.get("RISTRETTO_CACHE", Path.home() / ".cache" / "ristretto_grid"))
    dest.mkdir(parents=True)
    for f in (src.glob("*.npz") if src.is_dir() else []):
        if f.name.startswith(REBUILT) or ".tmp" in f.name:
            continue
        try:
            os.link(f, dest / f.name)
        except OSError:
            shutil.copy2(f, dest / f.name)
    return src


def _done(store: Path) -> dict:
    try:
        return Store.open(store, mode="r").done()
    except Exception:
        return {}


def _kill_wb_while_it_computes(hosts, sched: str, store: Path, env: dict, t0: float, certs: Path):
    """The runs in flight on host wb, then SIGKILL of every process of wb (nanny, worker,
    fork server, run process) at once: ``(line, killed, t_kill, done_before)``."""
    watch = subprocess.Popen(["ip", "netns", "exec", hosts.ns("client"), sys.executable, "-c", WATCH, sched,
                              hosts.addr("wb"), str(certs)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = watch.stdout.readline()            # the watcher gives up after 240 s
        killed = hosts.kill_host("wb")            # at once, while wb computes those runs
        t_kill = time.time() - t0
        done_before = set(_done(store))
        assert line.strip(), watch.communicate(timeout=60)[1]
    finally:
        watch.kill()
        watch.wait(30)
    return line, killed, t_kill, done_before


def _check_calibrations_built_at_once(cache: Path, src_cache: Path) -> List[str]:
    """The calibrations both hosts built at the same time: one valid file per artefact
    (returns their names)."""
    files = sorted(p.name for p in cache.iterdir())
    assert not [f for f in files if "tmp" in f], files
    built = [f for f in files if f.startswith(REBUILT)]
    assert sorted(f.split("-")[0] for f in built) == ["calib", "kl"], files   # one entry each
    for f in built:
        with np.load(cache / f, allow_pickle=False) as z:
            assert z.files and all(np.isfinite(z[k]).all() for k in z.files if z[k].dtype.kind == "f"), f
            if (src_cache / f).exists():        # bit-identical to the client's own build (but its timing)
                with np.load(src_cache / f, allow_pickle=False) as ref:
                    assert sorted(z.files) == sorted(ref.files), f
                    timing = ("calibration_s", "calibration_cpu_s", "calibration_jobs")
                    for k in ref.files:
                        if k in timing:
                            continue
                        if k == "R":    # the reconstructor's eigen-solve rounds with the BLAS thread count
                            np.testing.assert_allclose(z[k], ref[k], rtol=0, atol=1e-5 * np.abs(ref[k]).max(),
                                                       err_msg=f)
                        else:
                            assert np.array_equal(z[k], ref[k]), (f, k)
    return built


@pytest.mark.timeout(480)
def test_sweep_over_two_worker_hosts_survives_sigkill_of_one_host(hosts, tmp_path):
    cache = tmp_path / "shared-cache"            # RISTRETTO_CACHE on the "shared file system"
    src_cache = _shared_cache(cache)
    store = tmp_path / "multihost.zarr"
    env = dict(os.environ, RISTRETTO_CACHE=str(cache), PYTHONUNBUFFERED="1")
    env.pop("RISTRETTO_NO_CACHE", None)
    sched = f"tls://{hosts.addr('sched')}:{PORT}"
    dask = _dask_cli()
    certs = make_certs(tmp_path / "tls")       # the README's pipelines/tls_certs
    tls = lambda who: ["--tls-ca-file", str(certs / "ca.pem"), "--tls-cert", str(certs / f"{who}.pem"),
                       "--tls-key", str(certs / f"{who}.key")]
    t0 = time.time()
    # the README's commands: scheduler host, then one worker per worker host (1 core each here)
    hosts.start("sched", "scheduler", [dask, "scheduler", *tls("scheduler")], env)
    for role in ("wa", "wb"):
        hosts.start(role, f"worker-{role}", [dask, "worker", sched, "--nworkers", "1", "--nthreads", "1",
                                             *tls("worker")], env)
    # the client: 6 real runs (smoke with 3 conditions, quick, 0.03 s); prepare=none so that the first
    # run of each host builds the missing calibrations at the same time in the shared cache
    sweep = [sys.executable, "-m", "ristretto_grid.cli", "sweep", "grid=smoke", "condition=p10,p50,p90", "fidelity=quick",
             "cluster=address", f"cluster.address={sched}", "cluster.prepare=none",
             f"cluster.tls_ca_file={certs / 'ca.pem'}", f"cluster.tls_cert={certs / 'client.pem'}",
             f"cluster.tls_key={certs / 'client.key'}",
             f"store={store}", "--no-progress"]
    client = hosts.start("client", "client", sweep, env)
    _wait_for(lambda: len(_done(store)) >= 2 or client.poll() is not None, 400, "2 runs stored", tmp_path)
    assert client.poll() is None, (tmp_path / "client.log").read_text()
    line, killed, t_kill, done_before = _kill_wb_while_it_computes(hosts, sched, store, env, t0, certs)
    in_flight = {k.split("-")[1] for k in json.loads(line)} - done_before
    assert len(killed) >= 3 and not hosts.pids("wb")          # nanny, worker, its run processes
    rc = client.wait(300)
    out = (tmp_path / "client.log").read_text()
    assert rc == 0, out

    ds = open_store(store)
    n = ds.sizes["run"]
    run_ids = [str(r) for r in ds["run"].values]
    status = [str(s) for s in ds["status"].values]
    workers = [str(w) for w in ds["worker"].values]
    summary = [ln for ln in out.splitlines() if " runs stored in " in ln][-1]
    stored = int(summary.split()[0])
    # every run stored exactly once, all ok, none missing
    assert n == 6 and len(set(run_ids)) == 6 and status == ["ok"] * 6, (status, out)
    assert stored == 6, summary
    duplicated = stored - len(set(run_ids))
    # the runs of the dead host that were in flight were computed again, on host wa
    assert in_flight, f"wb's runs were stored before it was killed: {line}"
    wa = f"tls://{hosts.addr('wa')}:"
    assert all(workers[run_ids.index(r)].startswith(wa) for r in in_flight), (in_flight, run_ids, workers)
    by_host = {h: sum(w.startswith(f"tls://{hosts.addr(h)}:") for w in workers) for h in ("wa", "wb")}
    assert by_host["wa"] + by_host["wb"] == 6 and by_host["wb"] >= 1
    # the store is consistent: finite numbers, every run done, the lock released
    assert np.isfinite(ds["rho_star"].values).all() and np.isfinite(ds["strehl"].values).all()
    assert len(_done(store)) == 6 and not lock_path(store).exists()
    status_cmd = subprocess.run([sys.executable, "-m", "ristretto_grid.cli", "status", str(store)],
                                capture_output=True, text=True, env=env, timeout=120)
    assert "6/6 done: 6 ok" in status_cmd.stdout and "none running" in status_cmd.stdout, status_cmd.stdout
    built = _check_calibrations_built_at_once(cache, src_cache)
    # a client without the certificates cannot use the cluster (plain TCP, or TLS with a key of its own)
    foreign = ("import sys\nfrom distributed import Client\nfrom distributed.security import Security\n"
               "for a, s in ((sys.argv[1].replace('tls://', 'tcp://'), None), (sys.argv[1], Security.temporary())):\n"
               "    try:\n        Client(a, security=s, timeout='5s'); print('CONNECTED', a)\n"
               "    except Exception as exc:\n        print('refused', a, type(exc).__name__)\n")
    r = subprocess.run(["ip", "netns", "exec", hosts.ns("client"), sys.executable, "-c", foreign, sched],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.stdout.count("refused") == 2 and "CONNECTED" not in r.stdout, (r.stdout, r.stderr[-2000:])
    print(f"\nmulti-host sweep: {stored} runs stored ({by_host['wa']} by host wa, {by_host['wb']} by host wb, "
          f"killed after {len(done_before)} stored, at {t_kill:.0f} s), in flight on the killed host and "
          f"retried on wa: {len(in_flight)}, duplicated: {duplicated}; {len(killed)} processes of wb killed; "
          f"built by both hosts at once: {', '.join(built)}; {time.time() - t0:.0f} s in all")
