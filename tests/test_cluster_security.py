"""Only the sweep's owner can use its Dask cluster: the embedded LocalCluster speaks TLS with
certificates of its own and listens on 127.0.0.1 only; ``cluster=address`` connects with the
README's certificates to a TLS scheduler; a foreign client without the credentials can neither
connect nor run code; an address that is not a Dask scheduler fails within
``cluster.connect_timeout_s`` with one line. Everything listens on 127.0.0.1 and ends by itself."""
from __future__ import annotations

import http.server
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest

from ristretto_grid.config import ConfigError
from ristretto_grid.grid import cluster as gcluster
from ristretto_grid.grid.cluster import ClusterStartError, connect_address

ROOT = Path(__file__).resolve().parents[1]
FAKE = "cluster.runner=ristretto_grid.grid.testing:fake_simulate"

# A foreign client on this host: the Client(...).run(os.getuid) at the scheduler, then
# Dask's identity request at every listener (scheduler, workers, nannies), each in plain TCP
# and in TLS with certificates of its own. Prints one JSON line: what got through.
FOREIGN = r"""
import asyncio, json, os, sys
from distributed import Client
from distributed.comm import connect
from distributed.security import Security

sched, listeners = sys.argv[1], json.loads(sys.argv[2])
own = Security.temporary()
got = []
for addr, sec in ((sched.replace("tls://", "tcp://"), None), (sched, own)):
    try:
        c = Client(addr, security=sec, timeout="5s")
        got.append(["Client.run", addr, c.run(os.getuid)])
    except Exception as exc:
        pass

async def identity(addr, sec):
    args = (sec or Security()).get_connection_args("client")
    comm = await asyncio.wait_for(connect(addr, timeout=5, **args), 10)
    await comm.write({"op": "identity", "reply": True})
    return await asyncio.wait_for(comm.read(), 10)

for a in listeners:
    for addr, sec in ((a.replace("tls://", "tcp://"), None), (a, own)):
        try:
            got.append(["identity", addr, str(asyncio.run(identity(addr, sec)))[:80]])
        except BaseException:
            pass
print(json.dumps(got), flush=True)
"""


def _env():
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))


def make_certs(d: Path) -> Path:
    """The README's certificates: ``pipelines/tls_certs DIR`` (skipped without openssl)."""
    r = subprocess.run([str(ROOT / "pipelines" / "tls_certs"), str(d)], capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        pytest.skip(f"pipelines/tls_certs failed (openssl?): {r.stderr.strip()[-300:]}")
    return d


def _listening(procs):
    out = []
    for p in procs:
        try:
            conns = p.net_connections(kind="inet")
        except (psutil.Error, AttributeError):
            conns = p.connections(kind="inet")
        out += [c.laddr for c in conns if c.status == psutil.CONN_LISTEN]
    return out


def test_the_embedded_cluster_is_tls_on_127_0_0_1_and_refuses_a_foreign_client():
    from distributed import Client

    lc = gcluster.local_cluster({"n_workers": 1})
    try:
        c = Client(lc)
        assert lc.scheduler_address.startswith("tls://127.0.0.1:")
        assert os.getpid() in c.run(os.getpid).values() or c.run(os.getpid)     # the owner runs code
        info = c.scheduler_info()
        workers = list(info["workers"])
        nannies = [w.get("nanny") for w in info["workers"].values() if w.get("nanny")]
        assert workers and all(w.startswith("tls://127.0.0.1:") for w in workers + nannies)
        # every listening socket of the cluster (scheduler, its HTTP/dashboard server, workers,
        # nannies) is on 127.0.0.1
        me = psutil.Process()
        socks = _listening([me, *me.children(recursive=True)])
        assert socks and all(a.ip == "127.0.0.1" for a in socks), socks
        r = subprocess.run([sys.executable, "-c", FOREIGN, lc.scheduler_address, json.dumps(workers + nannies)],
                           capture_output=True, text=True, timeout=240, env=_env())
        assert r.returncode == 0, r.stderr[-2000:]
        assert json.loads(r.stdout.strip().splitlines()[-1]) == [], r.stdout
        c.close()
    finally:
        lc.close()


def test_the_dashboard_address_binds_127_0_0_1_unless_a_host_is_written():
    f = gcluster.local_dashboard_address
    assert f(None) == "127.0.0.1:0" and f(":8787") == "127.0.0.1:8787" and f("8787") == "127.0.0.1:8787"
    assert f("0.0.0.0:8787") == "0.0.0.0:8787"


def _start(cmd, log: Path):
    return subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT, env=_env(), start_new_session=True)


def test_cluster_address_with_the_readme_certificates_and_without_them(tmp_path):
    certs = make_certs(tmp_path / "tls")
    tls = lambda who: ["--tls-ca-file", str(certs / "ca.pem"), "--tls-cert", str(certs / f"{who}.pem"),
                       "--tls-key", str(certs / f"{who}.key")]
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    sfile = tmp_path / "scheduler.json"
    procs = [_start([*dask, "--host", "127.0.0.1", "--port", "0", "--no-dashboard", "--scheduler-file",
                     str(sfile), *tls("scheduler")], tmp_path / "scheduler.log")]
    try:
        t0 = time.time()
        while not (sfile.exists() and sfile.stat().st_size) and time.time() - t0 < 120:
            time.sleep(0.2)
        addr = json.loads(sfile.read_text())["address"]
        assert addr.startswith("tls://127.0.0.1:")
        procs.append(_start([sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nworkers", "1",
                             "--nthreads", "1", "--no-dashboard", *tls("worker")], tmp_path / "worker.log"))
        cfg = {"kind": "address", "address": addr, "tls_ca_file": str(certs / "ca.pem"),
               "tls_cert": str(certs / "client.pem"), "tls_key": str(certs / "client.key"), "connect_timeout_s": 20}
        gcluster._check_address_security(cfg)
        c = connect_address(cfg)
        try:
            c.wait_for_workers(1, timeout=120)
            assert c.submit(os.getpid, pure=False).result(timeout=60) != os.getpid()
        finally:
            c.close()
        # without the certificates, or with another CA's: one line, no connection
        other = make_certs(tmp_path / "other-ca")
        for bad, match in (({"address": addr.replace("tls://", "tcp://")}, "closes plain connections"),
                           (dict(cfg, tls_cert=str(other / "client.pem"), tls_key=str(other / "client.key")),
                            "TLS")):
            t = time.time()
            with pytest.raises(ClusterStartError, match=match) as exc:
                connect_address(dict(bad, connect_timeout_s=10))
            assert "\n" not in str(exc.value) and time.time() - t < 20
    finally:
        for p in procs:
            p.kill()
            p.wait(30)


def test_cluster_address_tls_settings_that_cannot_work_are_config_errors(tmp_path):
    certs = make_certs(tmp_path / "tls")
    ok = {"kind": "address", "address": "tls://h:8786", "tls_ca_file": str(certs / "ca.pem"),
          "tls_cert": str(certs / "client.pem"), "tls_key": str(certs / "client.key")}
    gcluster._check_address_security(ok)
    for bad, match in ((dict(ok, tls_cert=None), "cluster.tls_cert is needed"),
                       (dict(ok, tls_ca_file=str(tmp_path / "nope.pem")), "not a readable file"),
                       (dict(ok, address="tcp://h:8786"), "tls://h:8786"),
                       ({"kind": "address", "address": "tls://h:8786"}, "needs cluster.tls_ca_file"),
                       (dict(ok, connect_timeout_s=0), "connect_timeout_s")):
        with pytest.raises(ConfigError, match=match):
            gcluster._check_address_security(bad)


class _Services:
    """Three TCP services that are not Dask, on 127.0.0.1: one silent, one HTTP server (what
    the dashboard port is), one that sends a banner (what 3 EiB 'message lengths' come from)."""

    def __init__(self) -> None:
        self.socks = []
        self.silent = self._listen(lambda c: None)
        self.banner = self._listen(lambda c: c.sendall(b"SSH-2.0-OpenSSH_9.6\r\n" * 20))
        self.httpd = http.server.HTTPServer(("127.0.0.1", 0), http.server.BaseHTTPRequestHandler)
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()
        self.http = self.httpd.server_address[1]

    def _listen(self, on_accept) -> int:
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        s.listen()
        self.socks.append(s)

        def loop():
            while True:
                try:
                    c, _ = s.accept()
                except OSError:
                    return
                self.socks.append(c)
                on_accept(c)

        threading.Thread(target=loop, daemon=True).start()
        return s.getsockname()[1]

    def close(self) -> None:
        self.httpd.shutdown()
        for s in self.socks:
            s.close()


def test_an_address_that_is_not_a_dask_scheduler_fails_within_connect_timeout_s():
    svc = _Services()
    try:
        for port in (svc.silent, svc.http, svc.banner):
            t = time.time()
            with pytest.raises(ClusterStartError, match="scheduler") as exc:
                connect_address({"address": f"tcp://127.0.0.1:{port}", "connect_timeout_s": 3})
            assert time.time() - t < 3 + 6 and "\n" not in str(exc.value), (port, str(exc.value))
        free = socket.socket()
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
        free.close()                        # nothing listens there
        with pytest.raises(ClusterStartError, match="nothing listens there"):
            connect_address({"address": f"tcp://127.0.0.1:{port}", "connect_timeout_s": 3})
    finally:
        svc.close()


def test_the_sweep_command_on_a_service_that_is_not_dask_exits_4_with_one_line(tmp_path):
    svc = _Services()
    try:
        store = tmp_path / "s.zarr"
        r = subprocess.run([sys.executable, "-m", "ristretto_grid.cli", "sweep", "grid=smoke", FAKE, "cluster=address",
                            f"cluster.address=tcp://127.0.0.1:{svc.silent}", "cluster.connect_timeout_s=3",
                            f"store={store}", "--no-progress"], capture_output=True, text=True, timeout=300, env=_env())
    finally:
        svc.close()
    assert r.returncode == 4, (r.stdout, r.stderr)
    assert "did not answer as a Dask scheduler within cluster.connect_timeout_s=3 s" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
