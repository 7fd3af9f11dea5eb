"""Executing a sweep's runs on Dask distributed, one run per worker at a time.

:class:`Executor` is what the sweep uses: it starts or joins the cluster (``grid.cluster``),
says how many runs may be in flight, and submits each :class:`Task` as :func:`execute`,
which runs it in a child process of its worker (``grid.isolation``: ``cluster.isolation``,
memory limits, timeouts, the environment of the run processes).

The names of both modules stay importable from here (``from ristretto_grid.grid.executor
import Task, execute, local_cluster, ...``). The fork server of the run processes preloads
this module, so nothing here imports Dask at module level.
"""
from __future__ import annotations

import logging
import time
from typing import Any, Callable, Optional

from ..config import cluster_config
from .cluster import (ClusterLike, ClusterStartError, SigintDeferred, _SubmitErrors, check_cluster, connect_address,
                      dashboard_line, local_cluster, slurm_cluster, start_slurm)
from .isolation import (OUTCOMES, RUN_PROCESS_UNSET_ENV, ServerStartError, Task, TaskResult, execute,
                        function_exists, load_function, parse_memory_limit, task_env)
# private helpers that grid/testing.py and the tests import from here
from .isolation import _allow_children, _release_fork_server, _shadowing_files, _total_memory  # noqa: F401

__all__ = [
    "ClusterStartError", "Executor", "OUTCOMES", "RUN_PROCESS_UNSET_ENV", "ServerStartError",
    "SigintDeferred", "Task", "TaskResult", "check_cluster", "connect_address", "dashboard_line", "execute",
    "function_exists", "load_function", "local_cluster", "parse_memory_limit", "resolve_prepare",
    "slurm_cluster", "start_slurm", "task_env",
]

log = logging.getLogger(__name__)


def resolve_prepare(cluster: ClusterLike) -> Optional[str]:
    """Dotted path of the calibration pre-warm function, or None."""
    c = cluster_config(cluster)
    prep = c.prepare
    if prep in ("", "none"):
        return None
    if prep == "auto":
        cand = c.runner.split(":", 1)[0] + ":prepare_instrument"
        return cand if function_exists(cand) else None
    return prep


class Executor:
    """A Dask client for a sweep (context manager): starts/joins the cluster, submits tasks."""

    def __init__(self, cluster: ClusterLike, client: Any = None,
                 log: Optional[Callable[[str], None]] = None) -> None:
        self.cfg = cluster_config(cluster)
        self.client = client
        self.cluster = None
        self._own_client = client is None
        self.log = log or (lambda s: None)
        self._slots = 1
        self._slots_t = 0.0
        self._catcher: Optional[_SubmitErrors] = None

    def __enter__(self) -> "Executor":
        from distributed import Client   # local: Dask stays out of the fork server

        if self.client is None:
            kind = self.cfg.kind
            if kind == "local":
                self.cluster = local_cluster(self.cfg)
                self.client = Client(self.cluster)
            elif kind == "address":
                self.client = connect_address(self.cfg)
            else:
                self.cluster, self.client, self._catcher = start_slurm(self.cfg, self.log)
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def dashboard_line(self) -> str:
        return dashboard_line(self.client)

    def close(self) -> None:
        if self._own_client and self.client is not None:
            try:
                self.client.close(timeout=10)
            except Exception as exc:   # shutting down: what is stored is stored
                log.warning("closing the Dask client: %s: %s", type(exc).__name__, exc)
            self.client = None
        if self.cluster is not None:
            try:
                self.cluster.close(timeout=20)
            except Exception as exc:
                log.warning("closing the Dask cluster: %s: %s", type(exc).__name__, exc)
            self.cluster = None
        if self._catcher is not None:
            self._catcher.remove()
            self._catcher = None

    def slots(self) -> int:
        """Runs that may be in flight: one per worker (re-read every 2 s)."""
        now = time.monotonic()
        if now - self._slots_t > 2.0:
            try:
                self._slots = max(1, len(self.client.nthreads()))
            except (OSError, TimeoutError) as exc:   # scheduler briefly unreachable: keep the last count
                log.debug("reading the workers of the cluster: %s", exc)
            self._slots_t = now
        return self._slots

    def submit(self, task: Task, key: str):
        return self.client.submit(execute, task, key=key, pure=False, retries=0)
