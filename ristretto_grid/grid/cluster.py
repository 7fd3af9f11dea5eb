"""Starting the Dask cluster of a sweep, and Ctrl-C while it starts and runs.

``cluster.kind``: ``local`` (an embedded LocalCluster with one single-threaded worker process
per core), ``address`` (join a running scheduler: :class:`~.executor.Executor`), ``slurm``
(dask-jobqueue SLURMCluster, one single-threaded worker per job). :func:`check_cluster`
refuses a configuration that cannot work before anything starts; a cluster that never gives
the sweep a worker raises :class:`ClusterStartError` (the CLI exits 4).

Security: the embedded LocalCluster speaks TLS with a key pair made for it alone
(``Security.temporary()``, in memory; its workers get it when they start) and listens on
127.0.0.1 only, its dashboard too: another local user cannot join it or run code in it.
``cluster=address`` connects with the certificates of ``cluster.tls_ca_file``,
``cluster.tls_cert`` and ``cluster.tls_key`` (or Dask's own ``distributed.comm.tls.*``
configuration) to a ``tls://`` scheduler, after checking within ``cluster.connect_timeout_s``
that the address answers as a Dask scheduler (:func:`probe_scheduler`). TLS only wraps the
messages between client, scheduler and workers; the runs themselves are not slowed.

Dask is imported inside the functions that start a cluster: the fork server of the run
processes preloads ``grid.executor`` (which imports this module) and needs no Dask.
"""
from __future__ import annotations

import asyncio
import importlib.util
import logging
import os
import shlex
import socket
import ssl
import shutil
import signal
import subprocess
import threading
import time
from multiprocessing import resource_tracker
from typing import Any, Callable, Dict, List, Mapping, Optional, Union

from ..config import ClusterConfig, ConfigError, cluster_config
from .isolation import parse_memory_limit, task_env

log = logging.getLogger(__name__)


class ClusterStartError(RuntimeError):
    """The cluster never gave the sweep a worker (no ``sbatch``, jobs refused or never
    started within ``cluster.slurm.wait_s``, scheduler unreachable): the CLI exits 4."""


#: a cluster block: the schema's ClusterConfig, or a mapping normalised by config.cluster_config
ClusterLike = Union[ClusterConfig, Mapping[str, Any]]


def check_cluster(cluster: ClusterLike) -> None:
    """ConfigError for a cluster configuration that cannot work (before anything starts)."""
    c = cluster_config(cluster)
    kind = c.kind
    if kind not in ("local", "address", "slurm"):
        raise ConfigError(f"cluster.kind={kind!r}: one of local, address, slurm")
    if kind == "address" and not c.address:
        raise ConfigError("cluster=address needs cluster.address=tcp://HOST:PORT")
    if kind == "address":
        _check_address_security(c)
    if c.isolation not in ("forkserver", "spawn", "none"):
        raise ConfigError(f"cluster.isolation={c.isolation!r}: one of forkserver, spawn, none")
    if c.n_workers is not None and c.n_workers < 1:
        raise ConfigError("cluster.n_workers must be >= 1 (or null: one per core)")
    if c.max_attempts < 1:
        raise ConfigError("cluster.max_attempts must be >= 1")
    if c.run_timeout_s is not None and c.run_timeout_s <= 0:
        raise ConfigError("cluster.run_timeout_s must be > 0 s (or null)")
    if kind == "slurm" and c.slurm.wait_s <= 0:
        raise ConfigError("cluster.slurm.wait_s must be > 0 s")
    try:
        parse_memory_limit(c.memory_limit)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"cluster.memory_limit={c.memory_limit!r}: a size (2GB, 512MiB), a "
                          f"fraction of the host's memory (0.25), auto or none ({exc})") from None
    if ":" not in c.runner:
        raise ConfigError(f"cluster.runner={c.runner!r}: must look like 'package.module:function'")


#: the TLS files of ``cluster=address`` (config key -> what it is)
TLS_KEYS = {"tls_ca_file": "the cluster's CA certificate", "tls_cert": "this client's certificate",
            "tls_key": "its private key"}


def _check_address_security(cluster: ClusterLike) -> None:
    """ConfigError for ``cluster=address`` TLS settings that cannot work."""
    c = cluster_config(cluster)
    if not c.connect_timeout_s > 0:
        raise ConfigError(f"cluster.connect_timeout_s={c.connect_timeout_s!r}: must be > 0 s")
    given = {k: getattr(c, k) for k in TLS_KEYS if getattr(c, k)}
    addr = c.address or ""
    if not given:
        if addr.startswith("tls://"):
            from distributed.security import Security   # local: Dask stays out of the fork server

            if not Security().tls_ca_file:     # nor in Dask's configuration (distributed.comm.tls.*)
                raise ConfigError(f"cluster.address={addr}: a tls:// scheduler needs "
                                  "cluster.tls_ca_file, cluster.tls_cert and cluster.tls_key")
        return
    missing = [k for k in ("tls_ca_file", "tls_cert") if k not in given]
    if missing:
        raise ConfigError(f"cluster.{missing[0]} is needed with "
                          f"{', '.join('cluster.' + k for k in given)}: TLS with a scheduler takes the CA "
                          "certificate and this client's certificate (and key)")
    for k, v in given.items():
        if not os.path.isfile(str(v)) or not os.access(str(v), os.R_OK):
            raise ConfigError(f"cluster.{k}={v}: {TLS_KEYS[k]} (PEM) is not a readable file")
    if "://" in addr and not addr.startswith("tls://"):
        raise ConfigError(f"cluster.address={addr}: with cluster.tls_* the scheduler's address is "
                          f"tls://{addr.split('://', 1)[1]}")


def address_security(cluster: ClusterLike):
    """The client's :class:`distributed.security.Security` for ``cluster=address``: from
    ``cluster.tls_*`` when set, else Dask's configuration (``distributed.comm.tls.*``)."""
    from distributed.security import Security   # local: Dask stays out of the fork server

    c = cluster_config(cluster)
    if not c.tls_ca_file:
        return Security()
    return Security(tls_ca_file=c.tls_ca_file, tls_client_cert=c.tls_cert, tls_client_key=c.tls_key or None,
                    require_encryption=True)


def local_security():
    """A TLS key pair and CA made for one embedded cluster (in memory, never on disk)."""
    try:
        from distributed.security import Security   # local: Dask stays out of the fork server
        return Security.temporary()
    except ImportError as exc:     # Security.temporary needs the cryptography package
        raise ClusterStartError(f"the embedded cluster's TLS needs the Python package cryptography "
                                f"(pip install 'cryptography>=41'): {exc}") from None


async def _identity(address: str, connection_args: Mapping[str, Any], timeout: float) -> Any:
    from distributed.comm import connect   # local: Dask stays out of the fork server

    comm = await connect(address, timeout=timeout, **connection_args)
    try:
        await comm.write({"op": "identity", "reply": True})
        return await comm.read()
    finally:
        comm.abort()


def _cause(exc: BaseException) -> BaseException:
    """The innermost cause of ``exc`` (what a comm error wraps)."""
    seen = {id(exc)}
    while (exc.__cause__ or exc.__context__) is not None and id(exc.__cause__ or exc.__context__) not in seen:
        exc = exc.__cause__ or exc.__context__   # type: ignore[assignment]
        seen.add(id(exc))
    return exc


def probe_scheduler(address: str, security: Any, timeout_s: float) -> None:
    """ClusterStartError unless ``address`` answers Dask's identity request as a scheduler
    within ``timeout_s`` seconds.

    A service that is not Dask either never answers (the probe gives up after ``timeout_s``)
    or answers bytes that Dask would read as an absurd message length: the probe runs in a
    thread of its own with a hard deadline and turns every outcome into one line."""
    where = f"cluster=address: {address}"
    refused = ClusterStartError(f"{where}: nothing listens there (connection refused): is the scheduler "
                                "running, and is this its address (`dask scheduler` prints it)?")
    try:   # a plain TCP connect first: Dask's own connect retries a refusal until its timeout
        from distributed.comm.addressing import parse_address, parse_host_port   # local: Dask stays out of the fork server

        host, port = parse_host_port(parse_address(address)[1])
        socket.create_connection((host, port), timeout=timeout_s).close()
    except ConnectionRefusedError:
        raise refused from None
    except (OSError, ValueError):
        pass                                # unreachable or unparsable: the Dask probe says why
    out: Dict[str, Any] = {}

    def probe() -> None:
        try:
            out["reply"] = asyncio.run(asyncio.wait_for(
                _identity(address, security.get_connection_args("client"), timeout_s), timeout_s))
        except BaseException as exc:       # noqa: BLE001 - any failure is the answer
            out["error"] = exc

    t = threading.Thread(target=probe, name="scheduler-probe", daemon=True)
    t.start()
    t.join(timeout_s + 5.0)
    hint = ("is it the scheduler's port (`dask scheduler` listens on 8786; 8787 is its dashboard)? "
            "Raise cluster.connect_timeout_s for a slow network")
    err = out.get("error")
    if err is not None and isinstance(_cause(err), ConnectionRefusedError):
        raise refused
    if t.is_alive() or isinstance(err, (TimeoutError, asyncio.CancelledError)) \
            or isinstance(_cause(err) if err is not None else None, (TimeoutError, asyncio.CancelledError)):
        raise ClusterStartError(f"{where} did not answer as a Dask scheduler within cluster.connect_timeout_s="
                                f"{timeout_s:g} s: {hint}")
    if "error" in out:
        exc = out["error"]
        root = _cause(exc)
        if isinstance(root, ssl.SSLError) or isinstance(exc, ssl.SSLError):
            raise ClusterStartError(
                f"{where}: the TLS handshake failed ({type(root).__name__}: {root}): the scheduler's "
                "certificate must be signed by cluster.tls_ca_file, and cluster.tls_cert by the CA the "
                "scheduler trusts (--tls-ca-file)")
        if isinstance(exc, MemoryError) or isinstance(root, MemoryError):
            why = "it answered something that is not a Dask message"
        else:
            why = f"{type(root).__name__}: {str(root).splitlines()[0] if str(root) else ''}".rstrip(": ")
        closed = isinstance(root, (ConnectionError, EOFError)) or "Closed" in type(root).__name__
        if closed and address.startswith("tls://"):
            raise ClusterStartError(
                f"{where} closed the TLS connection ({why}): the scheduler refuses this client's "
                "certificate unless the CA it trusts (--tls-ca-file) signed cluster.tls_cert")
        tls = "" if not closed else (
            "; a scheduler started with --tls-* closes plain connections: give cluster.tls_ca_file, "
            "cluster.tls_cert, cluster.tls_key and a tls:// address")
        raise ClusterStartError(f"{where} is not a reachable Dask scheduler ({why}): {hint}{tls}")
    reply = out.get("reply")
    kind = reply.get("type") if isinstance(reply, dict) else None
    if kind != "Scheduler":
        what = f"a Dask {kind}" if isinstance(kind, str) else "not a Dask scheduler"
        raise ClusterStartError(f"{where} is {what}, not a scheduler: give the scheduler's address "
                                "(`dask scheduler` prints it)")


def connect_address(cluster: ClusterLike):
    """A Client of the running scheduler of ``cluster.address`` (checked first by
    :func:`probe_scheduler`); ClusterStartError with one line otherwise."""
    from distributed import Client   # local: Dask stays out of the fork server

    c = cluster_config(cluster)
    address = str(c.address)
    timeout_s = c.connect_timeout_s
    try:
        security = address_security(c)
    except (OSError, ssl.SSLError, ValueError) as exc:
        raise ClusterStartError(f"cluster=address: cannot load the TLS files ({type(exc).__name__}: {exc})") from None
    if security.require_encryption and not address.startswith("tls://"):
        address = "tls://" + address.split("://", 1)[-1]
    probe_scheduler(address, security, timeout_s)
    try:
        return Client(address, timeout=f"{timeout_s}s", security=security)
    except (OSError, TimeoutError, MemoryError) as exc:
        raise ClusterStartError(f"cluster=address: cannot reach the scheduler at {address} "
                                f"({type(exc).__name__}: {exc})") from None


class _SigintHeld:
    """Hold Ctrl-C while the cluster starts its processes (main thread only).

    SIGINT is blocked (not lost: it stays pending) while the worker processes are spawned, so
    that they inherit the blocked mask: a Ctrl-C (sent by the terminal to the whole process
    group) then reaches only this client, which stops the sweep and closes the cluster, instead
    of every worker and run printing its own KeyboardInterrupt traceback. A Ctrl-C pressed
    meanwhile is raised as KeyboardInterrupt once the cluster is up (``interrupted``)."""

    def __enter__(self) -> "_SigintHeld":
        self.active = threading.current_thread() is threading.main_thread() and hasattr(signal, "pthread_sigmask")
        self.interrupted = False
        if self.active:
            # multiprocessing's resource tracker, when it starts, unblocks SIGINT in the thread
            # that starts it (the cluster's event loop): start it now, before blocking
            resource_tracker.ensure_running()
            self._old_handler = signal.signal(signal.SIGINT, self._note)
            self._old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        return self

    def _note(self, signum: int, frame: Any) -> None:
        self.interrupted = True

    def __exit__(self, *exc: Any) -> None:
        if self.active:
            signal.pthread_sigmask(signal.SIG_SETMASK, self._old_mask)   # a pending SIGINT -> _note
            signal.signal(signal.SIGINT, self._old_handler)


class SigintDeferred:
    """Turn a Ctrl-C into a flag while the client waits on its futures (main thread only).

    A KeyboardInterrupt raised inside distributed's ``Client.sync`` (``wait``, ``result``) races
    its event loop, which then logs a traceback of its own. So the first Ctrl-C only sets
    :attr:`requested`; the sweep loop, which never blocks more than about a second, sees it
    between two waits and stops cleanly. A second Ctrl-C raises KeyboardInterrupt at once."""

    def __enter__(self) -> "SigintDeferred":
        self.requested = False
        self.active = threading.current_thread() is threading.main_thread()
        if self.active:
            self._old = signal.signal(signal.SIGINT, self._note)
        return self

    def _note(self, signum: int, frame: Any) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def check(self) -> None:
        """Raise KeyboardInterrupt here, outside any Dask call, if Ctrl-C was pressed."""
        if self.requested:
            raise KeyboardInterrupt

    def __exit__(self, *exc: Any) -> None:
        if self.active:
            signal.signal(signal.SIGINT, self._old)


def local_dashboard_address(value: Optional[str]) -> str:
    """``cluster.dashboard_address`` bound to 127.0.0.1 unless it names a host: null -> a free
    port, ``:8787`` or ``8787`` -> ``127.0.0.1:8787``; ``0.0.0.0:8787`` (every interface) only
    when written so."""
    v = str(value or ":0").strip()
    if v.isdigit():
        v = ":" + v
    return "127.0.0.1" + v if v.startswith(":") else v


def local_cluster(cluster: ClusterLike):
    """The embedded LocalCluster: one single-threaded worker process per core (their Ctrl-C
    is held: see :class:`_SigintHeld`), TLS with its own temporary certificates and every
    listener (scheduler, workers, nannies, dashboard) on 127.0.0.1."""
    import dask   # local: Dask stays out of the fork server (module docstring)
    from distributed import LocalCluster   # local: Dask stays out of the fork server

    c = cluster_config(cluster)
    n = c.n_workers or os.cpu_count() or 1     # n_workers null: one per core
    security = local_security()
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,   # the client retries
                          "distributed.worker.daemon": False}):
        with _SigintHeld() as held:
            lc = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                              memory_limit="auto",   # the worker's own; cluster.memory_limit bounds each run
                              host="127.0.0.1", protocol="tls://", security=security,
                              dashboard_address=local_dashboard_address(c.dashboard_address),
                              silence_logs=logging.ERROR)
    if held.interrupted:
        lc.close(timeout=20)
        raise KeyboardInterrupt
    return lc


def dashboard_line(client: Any) -> str:
    """Where the Dask dashboard of ``client``'s cluster is, or why there is none."""
    try:
        services = client.scheduler_info().get("services", {})
    except (OSError, TimeoutError) as exc:
        return f"Dask dashboard: unknown ({type(exc).__name__}: {exc})"
    bokeh = importlib.util.find_spec("bokeh") is not None
    if "dashboard" in services:
        need = "" if bokeh else " (its plots need bokeh: pip install 'bokeh>=3.1', or pip install -e '.[dashboard]')"
        return f"Dask dashboard: {client.dashboard_link}{need}"
    if not bokeh:
        return ("Dask dashboard: not available (it needs bokeh: pip install 'bokeh>=3.1', or "
                "pip install -e '.[dashboard]'; a fixed port with cluster.dashboard_address=:8787)")
    return "Dask dashboard: off on this cluster"


def slurm_cluster(cluster: ClusterLike, env: Optional[Mapping[str, str]] = None):
    """A dask-jobqueue SLURMCluster from ``cluster.slurm``: one worker per job (with
    ``cluster.slurm.cores`` threads; the sweep still gives each worker one run at a time).

    The scheduler starts locally; nothing is submitted until ``.scale()``.
    """
    from dask_jobqueue import SLURMCluster   # local: Dask stays out of the fork server

    s = cluster_config(cluster).slurm
    prologue = list(s.job_script_prologue)
    for k, v in sorted((env or {}).items()):
        prologue.append(f"export {k}={_shell_quote(v)}")
    kwargs: Dict[str, Any] = dict(
        cores=s.cores, processes=1, memory=s.memory,
        walltime=s.walltime, queue=s.queue, account=s.account,
        job_extra_directives=list(s.job_extra_directives),
        job_script_prologue=prologue,
        local_directory=s.local_directory, log_directory=s.log_directory,
        interface=s.interface,
    )
    if s.python:
        kwargs["python"] = s.python
    kwargs = {k: v for k, v in kwargs.items() if v is not None}
    return SLURMCluster(**kwargs)


class _SubmitErrors(logging.Filter):
    """Catches what dask-jobqueue logs when a job submission fails.

    ``SpecCluster`` submits jobs in background tasks: a failing ``sbatch`` is logged (by
    tornado, and again by asyncio as "Task exception was never retrieved") with its
    traceback, once per attempt, for ever.  Installed on those loggers, this keeps the
    errors (for one clear message) and drops the records after the first of each kind."""

    LOGGERS = ("tornado.application", "asyncio", "distributed.deploy.spec")

    def __init__(self) -> None:
        super().__init__()
        self.errors: List[str] = []

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            text = record.getMessage()
        except Exception:
            return True
        if "_correct_state" not in text and "sbatch" not in text:
            return True
        exc = record.exc_info[1] if record.exc_info else None
        self.errors.append(_submit_error_text(exc) if exc is not None else text.splitlines()[0])
        return False

    def install(self) -> "_SubmitErrors":
        for name in self.LOGGERS:
            logging.getLogger(name).addFilter(self)
        return self

    def remove(self) -> None:
        for name in self.LOGGERS:
            logging.getLogger(name).removeFilter(self)


def _submit_error_text(exc: BaseException) -> str:
    """The useful part of a dask-jobqueue submission error: the command's stderr."""
    text = str(exc)
    if "stderr:" in text:
        err = text.split("stderr:", 1)[1].strip()
        cmd = text.split("Command:", 1)[1].split("stdout:", 1)[0].strip() if "Command:" in text else ""
        return f"{err or '(no stderr)'} (exit status of `{cmd.split(' ')[0] or 'sbatch'}` non-zero)"
    return f"{type(exc).__name__}: {text}"


def _squeue_states(job_ids: List[str]) -> str:
    if not job_ids:
        return ""
    try:
        r = subprocess.run(["squeue", "-h", "-j", ",".join(job_ids), "-o", "%i %T %r"], capture_output=True,
                           text=True, timeout=10)
        lines = [ln.strip() for ln in r.stdout.splitlines() if ln.strip()]
        return "; ".join(lines) if lines else "squeue lists none of them (finished or failed: see their logs)"
    except Exception as exc:
        return f"squeue failed: {exc}"


def start_slurm(cfg: ClusterLike, log: Callable[[str], None]):
    """Submit ``cluster.n_workers`` SLURM jobs and wait until one worker has joined.

    ClusterStartError, with one message, when ``sbatch`` is missing or refuses the jobs, or
    when no worker joined within ``cluster.slurm.wait_s`` (the jobs are then cancelled).
    Returns ``(cluster, client, catcher)``."""
    from distributed import Client   # local: Dask stays out of the fork server

    cfg = cluster_config(cfg)
    wait_s = cfg.slurm.wait_s
    if shutil.which("sbatch") is None:
        raise ClusterStartError("cluster=slurm: `sbatch` is not on PATH: no SLURM here (run the sweep on "
                                "a login node of the cluster, or use cluster=local or cluster=address)")
    catcher = _SubmitErrors().install()
    cluster = client = None
    try:
        cluster = slurm_cluster(cfg, task_env(cfg))
        n = cfg.n_workers or 1     # n_workers null: one job
        cluster.scale(jobs=n)
        client = Client(cluster)
        t0 = time.monotonic()
        while True:
            if client.nthreads():
                if catcher.errors:
                    log(f"cluster=slurm: some worker jobs could not be submitted: {catcher.errors[0]}")
                return cluster, client, catcher
            if catcher.errors:
                raise ClusterStartError(f"cluster=slurm: the batch system refused the worker jobs: "
                                        f"{catcher.errors[0]}")
            if time.monotonic() - t0 > wait_s:
                ids = [str(j.job_id) for j in cluster.workers.values() if getattr(j, "job_id", None)]
                raise ClusterStartError(
                    f"cluster=slurm: no worker joined within cluster.slurm.wait_s={wait_s:g} s "
                    f"({len(ids)} of {n} jobs submitted{': ' + ', '.join(ids) if ids else ''}; "
                    f"{_squeue_states(ids) or 'none queued'}); they were cancelled. Raise "
                    "cluster.slurm.wait_s for a busy queue, or check cluster.slurm (queue, account, "
                    "memory, walltime) and the job logs (cluster.slurm.log_directory)")
            time.sleep(0.5)
    except BaseException:
        for obj in (client, cluster):
            try:
                if obj is not None:
                    obj.close(timeout=20)
            except Exception:
                pass
        catcher.remove()
        raise


def _shell_quote(v: str) -> str:
    return shlex.quote(str(v))

