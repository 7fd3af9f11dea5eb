"""Fixtures shared by the test modules.

* ``pupil32``: the VLT pupil on 32 px (WFS and KL-mode tests);
* ``smoke_plan``: the smoke grid expanded once per session (Hydra composition is slow);
* ``smoke_store``: a complete smoke store of the fake runner (all ok), written once per session;
* ``fake_dir``: the marker folder of the fake runners (``RISTRETTO_FAKE_DIR``);
* ``client``: a 2-worker Dask LocalCluster with a short worker TTL, one per test module;
* ``join_client``: the ``cluster=address`` overrides that join ``client`` (it speaks TLS).
"""
from __future__ import annotations

from pathlib import Path

import pytest

TTL_S = 2     # distributed.scheduler.worker-ttl of the test cluster (effective: max(2, 10 x 0.5 s) = 5 s)


@pytest.fixture(scope="session")
def pupil32():
    from ristretto_grid.optics.pupil import make_pupil

    return make_pupil(32)


@pytest.fixture(scope="session")
def smoke_plan():
    """The smoke grid (2 conditions x 2 loop settings)."""
    from ristretto_grid.grid.expand import expand

    return expand(["grid=smoke"])


@pytest.fixture(scope="session")
def smoke_store(tmp_path_factory, smoke_plan):
    """A finished smoke store of the fake runner (4 runs, all ok); do not modify it."""
    from ristretto_grid.analysis.testing import write_store

    return write_store(tmp_path_factory.mktemp("smoke-store") / "smoke.zarr", plan=smoke_plan)


@pytest.fixture
def fake_dir(tmp_path, monkeypatch):
    d = tmp_path / "fake"
    monkeypatch.setenv("RISTRETTO_FAKE_DIR", str(d))
    return d


@pytest.fixture(scope="module")
def client():
    import dask
    from distributed import Client

    from ristretto_grid.grid import executor as gexec

    with dask.config.set({"distributed.scheduler.worker-ttl": f"{TTL_S}s"}):
        cluster = gexec.local_cluster({"n_workers": 2})
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


@pytest.fixture
def join_client(client, tmp_path):
    """``cluster=address`` overrides that join the test cluster: its scheduler's address and,
    as it speaks TLS, its certificates written to files (readable by the owner only)."""
    def overrides(folder: Path = tmp_path / "tls") -> list:
        folder.mkdir(parents=True, exist_ok=True)
        sec = client.security
        ov = ["cluster=address", f"cluster.address={client.scheduler.address}"]
        for key, pem in (("tls_ca_file", sec.tls_ca_file), ("tls_cert", sec.tls_client_cert),
                         ("tls_key", sec.tls_client_key)):
            f = folder / f"{key}.pem"
            f.write_text(pem)
            f.chmod(0o600)
            ov.append(f"cluster.{key}={f}")
        return ov
    return overrides
