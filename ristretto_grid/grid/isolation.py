"""Running each task in a child process of its Dask worker (``cluster.isolation``).

Heartbeats by construction
--------------------------
A simulation can hold the GIL for minutes (numba, long numpy calls, pure-Python loops).
In a Dask worker that would starve the worker's event loop: no heartbeat reaches the
scheduler, which after ``distributed.scheduler.worker-ttl`` restarts the worker and
reschedules the run.  Here the task never runs the simulation in the worker process: the
worker's task thread hands it to a child process and waits on a pipe with
``Connection.poll`` (a C call that releases the GIL), so the worker keeps heartbeating
whatever the child does.  ``cluster.isolation``:

* ``forkserver`` (default): one persistent child per worker (thread), forked from a
  multiprocessing fork server that has already imported the runner's module; it runs the
  worker's runs one after the other (what the runner caches in its process, e.g. a built
  instrument, carries over) and is replaced when it dies;
* ``spawn``: a fresh interpreter per run (~1-3 s of imports per run);
* ``none``: in the worker itself (debugging only: a GIL-holding run gets the worker killed,
  and the run allocates with the nanny's ``MALLOC_TRIM_THRESHOLD_``, see below).

Children die with their parent (``PR_SET_PDEATHSIG`` on Linux; the fork server exits when
its worker dies), so killing a worker or the whole sweep leaves nothing running.

The run processes start with the worker's environment less ``RUN_PROCESS_UNSET_ENV``: Dask's
nanny gives its worker ``MALLOC_TRIM_THRESHOLD_=65536`` (``distributed.nanny.pre-spawn-environ``),
which keeps a worker's memory small but, by fixing glibc's thresholds, hands every temporary
array over 128 KiB fresh pages from the kernel. A run process allocates with glibc's defaults,
as a plain ``simulate`` does (the measurement: ``docs/findings/executor.md``).

A task is a :class:`Task` and comes back as a :class:`TaskResult` (dataclasses, picklable).
Outcomes of a task (``TaskResult.outcome``): ``returned`` (a record; its own status may be
ok/diverged/failed), ``raised`` (the runner raised: stored failed, not retried),
``crashed`` (the child process died, e.g. ``os._exit`` or a segfault: retried by the
client up to ``cluster.max_attempts``), ``timeout`` (``cluster.run_timeout_s`` exceeded),
``memory`` (the run process went over ``cluster.memory_limit`` and was killed: stored failed
with the reason "memory limit ...", not retried; the worker lives on and takes the next run).

Memory limit
------------
``cluster.memory_limit`` bounds the resident memory (RSS) of each run's process (with its
children, re-listed every 5 s), where the simulation lives, not that of the Dask worker (which
Dask's own memory monitor watches and which stays ~100 MB).  The worker thread that waits for
the run samples it every ``MEMORY_POLL_S`` and kills the run process when it is over, so a run
can exceed the limit by what it allocates in that time.  Values: ``auto`` (the Dask worker's own
memory limit: ``dask worker --memory-limit``, by default the host's memory divided by its
workers; ``cluster.slurm.memory`` for SLURM jobs), a size (``2GB``, ``1500MiB``, bytes), a
fraction of the host's memory (``0.25``), or ``none``.  It does not apply with ``isolation=none``.

The fork server preloads this module (through ``grid.executor``), so Dask and psutil are
imported only inside the worker-side functions that use them, never by a run process.
"""
from __future__ import annotations

import ctypes
import dataclasses
import importlib
import logging
import math
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from multiprocessing import forkserver, util
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Union

from ..config import ClusterConfig, cluster_config
from ..config import parse_memory_limit as config_parse_memory_limit
from .provenance import now_iso

ENV_PREFIX = "RISTRETTO_"
MEMORY_POLL_S = 0.2        # how often a run's resident memory is sampled (when limited)
#: worker environment variables that the run processes do not inherit (see the module docstring):
#: a run process allocates with glibc's defaults, as a plain ``simulate`` does
RUN_PROCESS_UNSET_ENV = ("MALLOC_TRIM_THRESHOLD_",)

log = logging.getLogger(__name__)

#: What can become of a task (see the module docstring).
OUTCOMES = ("returned", "raised", "crashed", "timeout", "memory")


# --------------------------------------------------------------------------- tasks and results
@dataclass
class Task:
    """One unit of work for a worker: ``function(config)`` in a child process."""
    kind: str                                   # "run" (a record comes back) | "prepare" (calibration pre-warm)
    function: str                               # "package.module:function"
    config: Dict[str, Any]                      # the resolved plain config of the run
    run_id: str = ""
    attempt: int = 1                            # 1-based try of this run
    env: Dict[str, str] = field(default_factory=dict)    # environment variables set for the run
    isolation: str = "forkserver"               # forkserver | spawn | none (cluster.isolation)
    timeout_s: Optional[float] = None           # cluster.run_timeout_s (runs only)
    memory_limit: Optional[str] = None          # cluster.memory_limit (runs only): auto | size | fraction | none
    memory_limit_bytes: Optional[int] = None    # resolved on the worker (parse_memory_limit)
    preload: List[str] = field(default_factory=list)     # modules the fork server imports once


@dataclass
class TaskResult:
    """What came of a :class:`Task` (never an exception: errors are in ``error``)."""
    outcome: str                                # one of OUTCOMES
    record: Any = None                          # the runner's return value (outcome "returned")
    error: str = ""                             # "ExcType: message" or why the process died
    traceback: str = ""
    exitcode: Optional[int] = None              # of a crashed run process
    host: str = ""
    worker: str = ""                            # Dask worker address
    start_time: str = ""                        # ISO 8601, UTC
    end_time: str = ""
    wall_s: float = float("nan")                # seconds the task took on the worker
    kind: str = ""
    run_id: str = ""
    attempt: int = 1


# --------------------------------------------------------------------------- helpers
def load_function(path: str) -> Callable:
    """``"package.module:function"`` -> the function (ImportError/AttributeError if absent)."""
    if ":" not in path:
        raise ValueError(f"function path {path!r} must look like 'package.module:function'")
    mod, name = path.split(":", 1)
    obj: Any = importlib.import_module(mod)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def function_exists(path: str) -> bool:
    try:
        load_function(path)
        return True
    except (ImportError, AttributeError, ValueError):
        return False


def task_env(cluster: Union[ClusterConfig, Mapping[str, Any]]) -> Dict[str, str]:
    """Environment a run needs on the worker: every RISTRETTO_* variable of the client,
    with RISTRETTO_CACHE set so that all workers share one calibration cache."""
    c = cluster_config(cluster)
    env = {k: v for k, v in os.environ.items() if k.startswith(ENV_PREFIX)}
    if c.cache_dir:
        env["RISTRETTO_CACHE"] = str(Path(c.cache_dir).expanduser().resolve())
    elif "RISTRETTO_CACHE" not in env and c.kind == "local":
        env["RISTRETTO_CACHE"] = str(Path.home() / ".cache" / "ristretto_grid")
    return env


def _total_memory() -> int:
    import psutil   # local: worker side only (module docstring)

    return int(psutil.virtual_memory().total)


def parse_memory_limit(value: Any, worker_limit: Optional[int] = None) -> Optional[int]:
    """``cluster.memory_limit`` -> bytes on this host (:func:`ristretto_grid.config.parse_memory_limit`)."""
    return config_parse_memory_limit(value, _total_memory, worker_limit)


def _worker_memory_limit() -> Optional[int]:
    try:
        from distributed import get_worker   # local: Dask stays out of the fork server

        w = get_worker()
        lim = getattr(getattr(w, "memory_manager", None), "memory_limit", None)
        return int(lim) if lim else None
    except Exception:
        return None


def _children(pid: int) -> List[Any]:
    """The descendants of a process (psutil scans every process: done every few seconds only)."""
    import psutil   # local: worker side only (module docstring)

    try:
        return psutil.Process(pid).children(recursive=True)
    except psutil.Error:
        return []


def _tree_rss(pid: int, children: Optional[List[Any]] = None) -> int:
    """Resident bytes of a process and of ``children`` (0 if it is gone)."""
    import psutil   # local: worker side only (module docstring)

    try:
        procs = [psutil.Process(pid)] + list(children or [])
    except psutil.Error:
        return 0
    total = 0
    for q in procs:
        try:
            total += q.memory_info().rss
        except psutil.Error:
            pass
    return total


def _fmt_mb(n: float, rounding: str = "nearest") -> str:
    """``n`` bytes in whole MiB, rounded to the nearest, ``up`` or ``down``."""
    mib = n / 2**20
    value = {"nearest": round, "up": math.ceil, "down": math.floor}[rounding](mib)
    return f"{value:.0f} MiB"


def _die_with_parent() -> None:
    """Linux: get SIGKILL when the parent dies (so orphaned runs never linger)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))   # PR_SET_PDEATHSIG
    except (OSError, AttributeError) as exc:   # pragma: no cover - not Linux
        log.debug("PR_SET_PDEATHSIG not available (%s): a run may outlive its worker", exc)


def _release_fork_server() -> bool:
    """In a child forked by the fork server: close our copy of the server's "alive" pipe.

    multiprocessing hands every forkserver child that pipe so that the server outlives all
    of them; with it closed, the server exits as soon as its worker dies, and this child
    then gets SIGKILL (PDEATHSIG) instead of finishing an orphaned run.

    The one use of multiprocessing internals (``forkserver._forkserver._forkserver_alive_fd``,
    CPython 3.8-3.13); ``tests/test_grid.py::test_release_fork_server_closes_the_alive_pipe``
    pins it. Returns whether the pipe was closed (False: not a forkserver child, or another
    Python whose internals differ; logged, and the child then ends with the fork server).
    """
    fs = getattr(forkserver, "_forkserver", None)
    if fs is None or not hasattr(fs, "_forkserver_alive_fd"):   # pragma: no cover - other Pythons
        log.warning("multiprocessing.forkserver has no _forkserver_alive_fd in this Python: "
                    "an orphaned run ends with its fork server, not at once")
        return False
    fd = fs._forkserver_alive_fd
    if fd is None:
        return False
    fs._forkserver_alive_fd = None
    try:
        os.close(fd)
    except OSError as exc:   # pragma: no cover - already closed
        log.debug("fork server alive pipe already closed: %s", exc)
        return False
    return True


_ENV_LOCK = threading.Lock()


@contextmanager
def _run_process_environ(**set_vars: str):
    """``os.environ`` as a new run process (or the fork server) must see it at its start: less
    ``RUN_PROCESS_UNSET_ENV``, plus ``set_vars``; restored on exit. The child copies the
    environment when it starts, so the change lasts only while it starts (under a lock: a
    worker may have several task threads)."""
    with _ENV_LOCK:
        keys = (*RUN_PROCESS_UNSET_ENV, *set_vars)
        saved = {k: os.environ.get(k) for k in keys}
        for k in RUN_PROCESS_UNSET_ENV:
            os.environ.pop(k, None)
        os.environ.update(set_vars)
        try:
            yield
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def _allow_children() -> None:
    """Let this (possibly daemonic) process start children.

    Dask nannies start daemonic worker processes, and multiprocessing refuses to start a
    child from a daemonic process. Our children are daemonic themselves and die with the
    worker (PDEATHSIG), which is the guarantee the daemon flag is meant to give.

    The one use of ``multiprocessing.process.BaseProcess._config`` (what ``daemon`` reads);
    pinned by ``tests/test_grid.py::test_allow_children_lets_a_daemon_start_a_child``.
    """
    proc = mp.current_process()
    if proc._config.get("daemon"):   # type: ignore[attr-defined]
        proc._config["daemon"] = False   # type: ignore[attr-defined]


def _call(task: Task) -> TaskResult:
    """Run the task's function here; never raises (the error is in the result)."""
    try:
        os.environ.update(task.env or {})
        fn = load_function(task.function)
        value = fn(task.config)
        if task.kind == "prepare":
            value = None
        return TaskResult("returned", record=value)
    except BaseException as exc:   # noqa: BLE001 - a run may raise anything
        if isinstance(exc, KeyboardInterrupt):
            raise
        return TaskResult("raised", error=f"{type(exc).__name__}: {exc}",
                          traceback=traceback.format_exc(limit=30))


def _send(conn: Any, result: TaskResult) -> bool:
    """Send the result to the worker; False when the worker is gone (a closed pipe)."""
    try:
        conn.send(result)
    except OSError:    # BrokenPipeError, ConnectionResetError: nobody waits for the result
        return False
    except Exception as exc:   # e.g. an unpicklable record: reported as the run's error
        try:
            conn.send(TaskResult("raised", error=f"cannot send the result back: {type(exc).__name__}: {exc}",
                                 traceback=traceback.format_exc(limit=10)))
        except OSError:
            return False
    return True


def _child_main(task: Task, conn: Any, parent_pid: Optional[int]) -> None:
    """One-shot child (isolation=spawn): run one task, send its result, exit."""
    _die_with_parent()
    if parent_pid is not None and os.getppid() != parent_pid:   # parent died before prctl
        os._exit(70)
    _send(conn, _call(task))
    conn.close()


def _server_main(conn: Any) -> None:
    """Persistent child (isolation=forkserver): run tasks from the pipe until it closes."""
    _die_with_parent()
    _release_fork_server()
    base_env = dict(os.environ)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        os.environ.clear()              # each run sees the worker's environment + its own
        os.environ.update(base_env)
        if not _send(conn, _call(task)):
            return                      # the worker died during the run: exit quietly


def _wait(conn: Any, proc: Any, timeout: Optional[float],
          memory_limit: Optional[int] = None, memory_label: str = "") -> TaskResult:
    """Wait for the child's result with the GIL released; crashed/timeout when it does not
    come, memory when the child's resident memory goes over ``memory_limit`` bytes."""
    t0 = time.monotonic()
    poll_s = MEMORY_POLL_S if memory_limit else 0.5
    kids: List[Any] = []
    kids_t = -1e9
    while True:
        if memory_limit:
            if time.monotonic() - kids_t > 5.0:
                kids, kids_t = _children(proc.pid), time.monotonic()
            rss = _tree_rss(proc.pid, kids)
            if rss > memory_limit:
                proc.kill()
                proc.join(10)
                return TaskResult("memory", error=f"memory limit: the run process used {_fmt_mb(rss, 'up')}, over "
                                                  f"cluster.memory_limit={memory_label} ({_fmt_mb(memory_limit, 'down')}), "
                                                  "and was killed")
        if conn.poll(poll_s):         # a C wait: the worker's event loop keeps running
            try:
                return conn.recv()
            except (EOFError, OSError):
                break
        if not proc.is_alive():
            if conn.poll(0):
                try:
                    return conn.recv()
                except (EOFError, OSError):   # died while sending: reported as crashed below
                    pass
            break
        if timeout and time.monotonic() - t0 > timeout:
            proc.kill()
            proc.join(10)
            return TaskResult("timeout", error=f"run exceeded cluster.run_timeout_s={timeout:g} s and was killed")
    proc.join(10)
    code = proc.exitcode
    how = f"signal {-code}" if code is not None and code < 0 else f"exit code {code}"
    return TaskResult("crashed", error=f"run process died ({how})", exitcode=code)


def _import_error(preload: List[str]) -> str:
    """Why the fork server could not start: its preload imported in a fresh interpreter
    (same flags, working directory and ``sys.path`` as the fork server), the last line of its
    error; "" if it imports."""
    code = "".join(f"import {m}\n" for m in preload) or "pass\n"
    env = dict(os.environ, PYTHONSAFEPATH="1", PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
    try:
        out = subprocess.run([sys.executable, *util._args_from_interpreter_flags(), "-c", code],
                             capture_output=True, text=True, timeout=120, env=env)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"{type(exc).__name__}: {exc}"
    if out.returncode == 0:
        return ""
    lines = [ln for ln in out.stderr.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit code {out.returncode}"


def _shadowing_files(directory: Optional[Path] = None) -> List[str]:
    """``*.py`` files or packages of ``directory`` (default: the working directory) named like a
    standard-library module (``inspect.py``): imported instead of it by a process that has the
    directory on its path."""
    d = Path(directory or os.getcwd())
    names = getattr(sys, "stdlib_module_names", ())
    try:
        found = [p.name for p in d.iterdir()
                 if (p.suffix == ".py" and p.stem in names) or (p.is_dir() and p.name in names
                                                                and (p / "__init__.py").exists())]
    except OSError:
        return []
    return sorted(found)


class _RunServer:
    """A child process of this worker that runs tasks one after the other.

    Forked from a fork server that has imported the runner's module, so starting it costs
    ~0.1 s once per worker; it keeps whatever the runner caches in its process (e.g. a
    built instrument) from one run to the next. Its parent is the fork server, which exits
    when this worker dies, and the child then gets SIGKILL (PR_SET_PDEATHSIG).

    The fork server is started with ``PYTHONSAFEPATH=1``: its ``python -c`` would otherwise
    put the working directory first on its path, where a file named like a standard module
    (a user's ``inspect.py``) shadows that module and the fork server dies at its start.
    """

    def __init__(self, preload: List[str]) -> None:
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(list(preload))
        _allow_children()
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_server_main, args=(child,), daemon=True, name="ristretto-run-server")
        try:
            # PYTHONSAFEPATH: read by the fork server's interpreter only
            with _run_process_environ(PYTHONSAFEPATH="1"):
                self.proc.start()
        except (EOFError, OSError) as exc:       # the fork server died while starting
            why = _import_error(list(preload))
            shadow = _shadowing_files()
            msg = f"could not start the run process: the multiprocessing fork server died ({type(exc).__name__}: {exc})"
            if why:
                msg += f"; importing {', '.join(preload)} fails: {why}"
            if shadow:
                msg += f"; the working directory {os.getcwd()} has {', '.join(shadow)}, named like a standard module"
            raise ServerStartError(msg) from exc
        finally:
            child.close()

    def alive(self) -> bool:
        return self.proc.is_alive()

    def run(self, task: Task) -> TaskResult:
        try:
            self.conn.send(task)
        except (OSError, EOFError):
            return TaskResult("crashed", error="run process died before the run started")
        return _wait(self.conn, self.proc, task.timeout_s, task.memory_limit_bytes, str(task.memory_limit))

    def close(self) -> None:
        try:
            self.conn.close()
        except OSError as exc:
            log.debug("closing the run server pipe: %s", exc)
        self.proc.join(2)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(5)


class ServerStartError(RuntimeError):
    """The run process of a worker could not be started (the message says why)."""


_SERVERS: Dict[int, _RunServer] = {}     # one per worker thread; process management only
_SERVERS_LOCK = threading.Lock()


def _run_on_server(task: Task) -> TaskResult:
    key = threading.get_ident()
    with _SERVERS_LOCK:
        srv = _SERVERS.get(key)
        if srv is None or not srv.alive():
            if srv is not None:
                srv.close()
            try:
                srv = _SERVERS[key] = _RunServer(list(task.preload))
            except ServerStartError as exc:   # not retried: the next start would fail the same way
                _SERVERS.pop(key, None)
                return TaskResult("raised", error=str(exc), traceback=traceback.format_exc(limit=10))
    result = srv.run(task)
    if result.outcome in ("crashed", "timeout", "memory"):
        with _SERVERS_LOCK:
            _SERVERS.pop(key, None)
        srv.close()
    return result


def _run_in_child(task: Task) -> TaskResult:
    """isolation=spawn: a fresh interpreter for this one run."""
    ctx = mp.get_context("spawn")
    _allow_children()
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child_main, args=(task, send, os.getpid()), daemon=True,
                       name=f"run-{task.run_id}")
    with _run_process_environ():
        proc.start()
    send.close()
    try:
        result = _wait(recv, proc, task.timeout_s, task.memory_limit_bytes, str(task.memory_limit))
    finally:
        recv.close()
    proc.join(30)
    if proc.is_alive():
        proc.kill()
        proc.join(5)
    return result


def _worker_address() -> str:
    from distributed import get_worker   # local: Dask stays out of the fork server

    try:
        return get_worker().address
    except ValueError:   # not in a Dask worker (isolation tests, direct calls)
        return ""


def execute(task: Task) -> TaskResult:
    """The Dask task: run ``task.function(task.config)`` in a child process (``task.isolation``).

    Never raises for what the run does: the :class:`TaskResult` says what happened, where
    (``host``, ``worker``) and when (``start_time``, ``end_time``, ``wall_s``).
    """
    start_iso, t0 = now_iso(), time.time()
    worker = _worker_address()
    isolation = task.isolation or "forkserver"
    if task.kind == "run" and isolation != "none":
        task = dataclasses.replace(task, memory_limit_bytes=parse_memory_limit(task.memory_limit,
                                                                               _worker_memory_limit()))
    if isolation == "none":
        result = _call(task)
    elif isolation == "spawn":
        result = _run_in_child(task)
    else:
        result = _run_on_server(task)
    return replace(result, host=socket.gethostname(), worker=worker, start_time=start_iso, end_time=now_iso(),
                   wall_s=time.time() - t0, kind=task.kind, run_id=task.run_id, attempt=task.attempt)

