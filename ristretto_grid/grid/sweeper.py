"""A sweep: expand the grid, open (or create) its store, compute what is not done.

``Sweep(overrides).run()`` is what ``ristretto-grid sweep`` does:

1. :func:`~ristretto_grid.grid.expand.expand` composes and validates every point on the
   client (nothing starts when one is bad) and removes duplicate identities;
2. the store is chosen (``store=PATH``, else the newest ``results/<grid>-*.zarr`` that
   already holds every point, else ``results/<grid>-<date>.zarr``) and locked;
3. an existing store that lacks some of the points is refused with what differs, unless
   ``extend`` (``--extend``) appends them; runs already done are skipped (resume);
4. one calibration pre-warm per distinct instrument (``prepare_instrument`` of the runner's
   module, when it exists) runs before the runs that use it, so that two workers never
   build the same calibration at once; the pre-warms share the cluster's slots: each gets
   ``RISTRETTO_CALIB_JOBS = slots // instruments`` processes (the calibration builds its
   matrices in that many mode batches, ``control.calibration``), the runs 1 (a run that must
   calibrate itself shares its machine with the other runs); a value the user set is kept;
5. runs are submitted one per worker (``slots``), and finished runs are written to the
   store by this client in batches (:meth:`~.store.Store.write_runs`, at most
   :data:`BATCH_RUNS` runs or :data:`BATCH_S` seconds after the first of the batch
   finished), their ``status`` last.  A run that raises or diverges is stored with its
   reason; a run whose process (or worker) died is retried up to ``cluster.max_attempts``
   times, then stored failed.  Ctrl-C writes the finished runs, then stops; SIGKILL of the
   client loses no stored run (at most the last batch of finished runs, not stored yet):
   the next sweep recomputes only the runs without a status;
6. on resume, every stored run is verified against its checksum first
   (:meth:`~.store.Store.verify`): a damaged run is marked not done and recomputed;
7. a write that fails with an ``OSError`` (a full disk or quota, a file system gone
   read-only, a permission taken away) stops the sweep with :class:`StoreWriteError`, one
   line: the runs of that batch stay not done (never ``failed``) and the same command resumes
   them once the store can be written; a lock that cannot be removed then is said in the same
   line (it is stale once the sweep has exited, and the next sweep on its host takes it over).
"""
from __future__ import annotations

import collections
import datetime as _dt
import errno
import logging
import os
import time
import uuid
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

from distributed import KilledWorker, wait
from tqdm import tqdm

from .. import record as rrec
from ..config import ConfigError, duration_s, flatten, physics_dict
from .executor import Executor, SigintDeferred, Task, TaskResult, check_cluster, function_exists, resolve_prepare, task_env
from .expand import Plan, Point, expand
from .lock import StoreLock, describe
from .paths import check_writable
from .provenance import code_version, provenance, threadpools
from .store import DONE_STATUSES, Store, load_config_yaml, note_attempt, stored_attempts

RESULTS_DIR = Path("results")
#: processes of a calibration (read by ``control.calibration.calibration_jobs``)
CALIB_JOBS_ENV = "RISTRETTO_CALIB_JOBS"

_log = logging.getLogger(__name__)
#: A batch of finished runs is written when it has this many runs ...
BATCH_RUNS = 64
#: ... or when its first run finished this many seconds ago (at most) ...
BATCH_S = 1.0
#: ... or this many times the duration of the previous write (at least BATCH_MIN_S): a batch
#: waits long only when writing is expensive (large stores), so the client spends at most
#: about 1/(1 + BATCH_WRITE_FACTOR) of its time writing while a finished run waits ~4 writes.
BATCH_WRITE_FACTOR = 4.0
BATCH_MIN_S = 0.05


class GridMismatch(ConfigError):
    """The store holds a different grid (and --extend was not given)."""


#: What to do about a write error, by errno (else: fix the file system).
_WRITE_ADVICE = {
    errno.ENOSPC: "free space", errno.EDQUOT: "free space (or raise the disk quota)",
    errno.EROFS: "make the file system writable again", errno.EACCES: "fix the permissions",
    errno.EPERM: "fix the permissions",
}


class StoreWriteError(RuntimeError):
    """The store could not be written (``OSError``: full disk, read-only, quota, permissions);
    nothing stored is lost and the runs not written are not done (the same command resumes
    them). One line: the CLI prints it and exits with status 4."""

    def __init__(self, store: Path, exc: OSError, not_written: int = 0) -> None:
        code = errno.errorcode.get(exc.errno, "") if exc.errno else ""
        what = f"{exc.strerror or exc}" + (f" ({code})" if code else "")
        lost = (f"; {not_written} finished run(s) could not be stored and are not done" if not_written else "")
        advice = _WRITE_ADVICE.get(exc.errno, "fix the file system")
        super().__init__(f"cannot write the store {store}: {what}{lost}. The runs stored before are "
                         f"intact; {advice} and run the same command again "
                         "to compute the runs that are not done")
        self.store = Path(store)
        self.errno = exc.errno
        self.not_written = not_written

    def add_lock_note(self, note: str) -> None:
        """Add why the store's lock is left behind to the (one-line) message."""
        self.args = (f"{self.args[0]}; {note}",)


def _release_lock(lock: StoreLock, log: Callable[[str], None], pending: Optional[BaseException]) -> None:
    """Release the sweep's lock; one that cannot be removed (the file system went read-only)
    is said in one line: in the message of the StoreWriteError that stops the sweep, else in
    the log. It stays, and is stale once this process has exited."""
    try:
        lock.release()
    except OSError as exc:
        note = (f"could not remove the lock {exc.filename or lock.path} ({exc.strerror or exc}); it is stale "
                "once this process has exited: the next sweep on this host takes it over")
        if isinstance(pending, StoreWriteError):
            pending.add_lock_note(note)
        else:
            log(f"warning: {note}")


@dataclass
class SweepResult:
    store: Path
    planned: int
    already_done: int = 0
    stored: int = 0
    counts: Dict[str, int] = field(default_factory=lambda: {s: 0 for s in rrec.STATUSES})
    retries: int = 0
    retried_failed: int = 0         # runs stored failed that --retry-failed recomputes
    kept_failed: int = 0            # runs stored failed and kept (no --retry-failed)
    damaged: int = 0
    prepared: int = 0
    wall_s: float = 0.0
    interrupted: bool = False
    messages: List[str] = field(default_factory=list)


# --------------------------------------------------------------------------- store choice
def default_store_path(plan: Plan, extend: bool = False, results_dir: Path = RESULTS_DIR) -> Path:
    """``store=PATH`` if given; else the newest store of this grid that holds every point
    (resume), else (``extend``) the newest store of this grid, else ``<grid>-<date>.zarr``."""
    if plan.store:
        return Path(plan.store)
    results_dir = Path(results_dir)
    ids = {p.run_id for p in plan.points}
    cands = sorted(results_dir.glob(f"{plan.grid_name}-*.zarr"), key=lambda p: p.stat().st_mtime,
                   reverse=True)
    for c in cands:
        try:
            if ids <= set(Store.open(c, mode="r").run_ids):
                return c
        except (OSError, ValueError, KeyError) as exc:   # not a store / damaged: not a candidate
            _log.warning("skipping %s as a store to resume: %s: %s", c, type(exc).__name__, exc)
    if extend and cands:
        return cands[0]
    return results_dir / f"{plan.grid_name}-{_dt.date.today().isoformat()}.zarr"


def _fmt(v: Any) -> str:
    return "[" + ", ".join(map(str, v)) + "]" if isinstance(v, (list, tuple)) else str(v)



def describe_difference(store: Store, plan: Plan, new: Sequence[Point]) -> str:
    """Human-readable difference between the grid of a store and a plan."""
    attrs = store.attrs
    grids = attrs.get("grids") or [attrs.get("grid") or {}]
    old = grids[-1] or {}
    now = plan.definition()
    diffs: List[str] = []
    if old.get("name") != now["name"]:
        diffs.append(f"grid name: stored {old.get('name')!r}, now {now['name']!r}")
    old_axes = {k: v for ax in old.get("axes", []) for k, v in ax.items()}
    new_axes = {k: v for ax in now["axes"] for k, v in ax.items()}
    for k in old_axes:
        if k not in new_axes:
            diffs.append(f"axis {k} {_fmt(old_axes[k])} is not swept now")
        elif list(old_axes[k]) != list(new_axes[k]):
            diffs.append(f"axis {k}: stored {_fmt(old_axes[k])}, now {_fmt(new_axes[k])}")
    for k in new_axes:
        if k not in old_axes:
            diffs.append(f"new axis {k} {_fmt(new_axes[k])}")
    key = lambda o: o.split("=", 1)[0]
    old_fixed = {key(o): o for o in old.get("overrides", [])}
    new_fixed = {key(o): o for o in now["overrides"]}
    for k in sorted(set(old_fixed) | set(new_fixed)):
        if old_fixed.get(k) != new_fixed.get(k):
            diffs.append(f"override {k}: stored {old_fixed.get(k, '(none)')}, now {new_fixed.get(k, '(none)')}")
    if not diffs:
        # Same definition, different identities: the resolved configs changed (code defaults
        # or conf/ files). Show it on one point that exists in both under the same label.
        labels = dict(zip(store.run_ids, store.strings("label")))
        by_label = {lab: rid for rid, lab in labels.items()}
        for p in new:
            if p.label in by_label:
                i = store.run_ids.index(by_label[p.label])
                old_cfg = physics_dict(load_config_yaml(store.strings("config_yaml")[i]))
                a, b = flatten(old_cfg), flatten(physics_dict(p.config))
                changed = [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
                shown = ", ".join(f"{k}: stored {a.get(k)!r}, now {b.get(k)!r}" for k in changed[:5])
                diffs.append(f"the grid definition is the same but the resolved configs differ "
                             f"(conf/ or code defaults changed), e.g. at {p.label}: {shown}")
                break
        else:
            diffs.append("the resolved configs differ (conf/ or code defaults changed)")
    return (f"store {store.path} holds a different grid: {len(new)} of the {len(plan.points)} runs asked "
            f"for are not in it (it has {len(store)} runs). Differences: " + "; ".join(diffs) +
            ". Add --extend to add these runs to this store, or give another store with store=PATH.")


# --------------------------------------------------------------------------- the sweep
class Sweep:
    """A planned sweep; ``run()`` computes what its store does not hold yet."""

    def __init__(self, overrides: Sequence[str] = (), *, extend: bool = False, retry_failed: bool = False,
                 plan: Optional[Plan] = None, results_dir: Path = RESULTS_DIR,
                 heartbeat_s: float = 60.0) -> None:
        self.overrides = list(overrides)
        self.extend = extend
        self.retry_failed = retry_failed
        self.heartbeat_s = heartbeat_s
        self.plan = plan if plan is not None else expand(self.overrides)
        check_cluster(self.plan.cluster_config)
        runner = self.plan.cluster_config.runner
        if not function_exists(runner):
            raise ConfigError(f"cluster.runner={runner!r} cannot be imported here "
                              "(is the simulator installed?)")
        self.store_path = check_writable(default_store_path(self.plan, extend, results_dir))

    # -- tasks
    def _task(self, kind: str, function: str, point: Point, attempt: int, env: Mapping[str, str]) -> Task:
        c = self.plan.cluster_config
        runner_module = c.runner.split(":", 1)[0]
        return Task(kind=kind, function=function, config=point.config, run_id=point.run_id,
                    attempt=attempt, env=dict(env), isolation=c.isolation,
                    timeout_s=c.run_timeout_s if kind == "run" else None,
                    memory_limit=c.memory_limit if kind == "run" else None,
                    preload=["ristretto_grid.grid.executor", runner_module])

    def _record_of(self, store: Store, point: Point, res: TaskResult, attempt: int):
        wl = [float(w) for w in point.config["piaan"]["wavelengths_m"]]
        if res.outcome == "returned":
            why = store.check_record(res.record)
            if why is None:
                return res.record
            return _failed_record(rrec.STATUS_FAILED, f"invalid record: {why}", wl)
        if res.outcome in ("raised", "memory"):     # deterministic: not retried
            return _failed_record(rrec.STATUS_FAILED, res.error, wl)
        if res.outcome == "timeout":   # not retried: the same run would time out again
            return _failed_record(rrec.STATUS_FAILED, res.error + "; not retried (sweep --retry-failed "
                                  "recomputes it, e.g. with a longer cluster.run_timeout_s)", wl)
        extra = f" (attempt {attempt} of {self.plan.cluster_config.max_attempts}; sweep --retry-failed recomputes it)"
        return _failed_record(rrec.STATUS_FAILED, res.error + extra, wl)

    def run(self, *, client: Any = None, progress: bool = False, progress_lines: bool = False,
            log: Optional[Callable[[str], None]] = None) -> SweepResult:
        """Compute the runs the store lacks (and, with ``retry_failed``, those stored failed);
        returns counts. ``client``: an existing Dask client to use instead of the configured
        cluster (tests, notebooks). ``progress``: a tqdm bar; ``progress_lines``: a log line per
        finished run and one every ``heartbeat_s`` meanwhile (batch logs, no TTY)."""
        user_log = log or (lambda s: None)
        t_start = time.time()
        plan, path = self.plan, self.store_path
        res = SweepResult(store=path, planned=len(plan.points))

        def log(msg: str) -> None:
            res.messages.append(msg)
            user_log(msg)

        prov = provenance()
        command = "ristretto-grid sweep " + " ".join(self.overrides)
        if self.retry_failed:
            command += " --retry-failed"
        try:
            lock = StoreLock(path, command).acquire()
        except OSError as exc:
            raise StoreWriteError(path, exc) from exc
        try:
            if lock.taken_over:
                log(f"took over the stale lock of a dead sweep ({describe(lock.taken_over)})")
            try:
                store = self._open_store(path, plan, prov, command, res, log)
            except OSError as exc:
                raise StoreWriteError(path, exc) from exc
            lock.pin()       # a store created just now: its identity lock too
            index = {rid: i for i, rid in enumerate(store.run_ids)}
            statuses = store.statuses()
            failed = [p for p in plan.points if statuses[index[p.run_id]] == rrec.STATUS_FAILED]
            redo = {p.run_id for p in failed} if self.retry_failed else set()
            todo = [p for p in plan.points
                    if statuses[index[p.run_id]] not in DONE_STATUSES or p.run_id in redo]
            res.already_done = len(plan.points) - len(todo)
            res.retried_failed = len(redo)
            res.kept_failed = len(failed) - len(redo)
            try:
                store.log_command({"time": prov["time"], "command": command, "code_version": prov["code_version"],
                                   "host": prov["host"], "pid": os.getpid(), "planned": len(plan.points),
                                   "to_compute": len(todo), "threadpools": prov.get("threadpools")})
            except OSError as exc:
                raise StoreWriteError(path, exc) from exc
            if plan.duplicates:
                log(f"{plan.duplicates} grid points have the same run identity as another one: computed once")
            if res.already_done:
                kept = f", of which {res.kept_failed} failed (--retry-failed recomputes them)" if res.kept_failed else ""
                log(f"{res.already_done} of {len(plan.points)} runs already in {path}: skipped{kept}")
            if res.retried_failed:
                log(f"recomputing {res.retried_failed} runs stored failed (--retry-failed)")
            if todo:
                self._compute(store, index, todo, res, client, progress, progress_lines, log)
        except BaseException as exc:
            _release_lock(lock, log, exc)
            raise
        _release_lock(lock, log, None)
        res.wall_s = time.time() - t_start
        return res

    def _open_store(self, path: Path, plan: Plan, prov: Mapping[str, Any], command: str,
                    res: SweepResult, log: Callable[[str], None]) -> Store:
        """Open (verify, extend) or create the sweep's store."""
        if not Store.exists(path):
            return Store.create(path, plan, prov, command)
        store = Store.open(path)
        stored = set(store.run_ids)
        new = [p for p in plan.points if p.run_id not in stored]
        if new and not self.extend:
            raise GridMismatch(describe_difference(store, plan, new))
        restored = store.restore_planned(plan)
        if restored:
            log(f"wrote the unreadable chunks of {', '.join(restored)} again from the plan")
        check = store.verify()
        if check.damaged:
            ids = store.run_ids
            res.damaged = len(check.damaged)
            first = next(iter(check.damaged.items()))
            log(f"{len(check.damaged)} stored run(s) failed their integrity check and are recomputed "
                f"(e.g. {ids[first[0]]}: {first[1]})")
            store.invalidate(check.damaged)
        if new:
            store.add_points(new, plan, command)
            log(f"extending {path} with {len(new)} runs")
        return store

    def _compute(self, store: Store, index: Dict[str, int], todo: List[Point], res: SweepResult,
                 client: Any, progress: bool, progress_lines: bool, log: Callable[[str], None]) -> None:
        _Scheduler(self, store, index, todo, res, progress, progress_lines, log).run(client)


class _Scheduler:
    """The compute loop of one sweep: submits the runs (one per worker slot, each after the
    calibration pre-warm of its instrument), collects them as they finish, retries those whose
    process died, and writes the finished ones to the store in batches (status last).

    Each pass of :meth:`_loop` writes a batch that is due, or else tops up the slots, shows the
    progress and collects what finished within a short wait (Ctrl-C is seen between waits)."""

    def __init__(self, sweep: "Sweep", store: Store, index: Dict[str, int], todo: List[Point],
                 res: SweepResult, progress: bool, progress_lines: bool, log: Callable[[str], None]) -> None:
        c = sweep.plan.cluster_config
        self.sweep, self.cluster, self.store, self.index, self.todo = sweep, c, store, index, todo
        self.res, self.log = res, log
        self.env = task_env(c)
        self.version = code_version()[0]
        self.max_attempts = c.max_attempts
        self.prepare = resolve_prepare(c)
        self.pending = collections.deque(longest_first(todo))
        self.attempts: Dict[str, int] = collections.Counter()
        self.ready: set = set()                    # instruments whose runs may start
        self.prep_futs: Dict[Any, str] = {}        # calibration pre-warms in flight: future -> instrument
        self.inflight: Dict[Any, tuple] = {}       # runs in flight: future -> (point, attempt)
        self.prior = stored_attempts(store)        # starts by earlier sweeps (a killed client's included)
        self.bar = _bar(len(todo), store.path.name, progress)
        self.eta = _CostEta(len(todo), {q.run_id: expected_cost(q) for q in todo})
        self.lines = _ProgressLines(self.eta, log, sweep.heartbeat_s) if progress_lines else None
        self.batch: List[tuple] = []               # finished runs not written yet: (point, record, meta)
        self.batch_t0 = 0.0                        # when the first run of the batch finished
        self.write_s = 0.0                         # duration of the last write
        self.run_env: Dict[str, str] = dict(self.env)
        self.prep_env: Dict[str, str] = dict(self.env)
        self.ex: Any = None
        self.sigint: Any = None

    # -- the sweep
    def run(self, client: Any) -> None:
        """Start (or join) the cluster and compute every run; on Ctrl-C the finished runs are
        written and the runs in flight cancelled; a failed write cancels them too."""
        with Executor(self.cluster, client=client, log=self.log) as ex, SigintDeferred() as sigint:
            self.ex, self.sigint = ex, sigint
            self.log(ex.dashboard_line())
            try:
                self._start()
                self._loop()
            except KeyboardInterrupt:
                self._interrupted()
                raise
            except StoreWriteError:
                self._cancel()
                raise
            finally:
                _postfix(self.bar, self.res, 0, 0)
                self.bar.close()

    def _start(self) -> None:
        """Note the workers' BLAS setup in the store; submit the calibration pre-warms."""
        pools = _worker_threadpools(self.ex.client)
        if pools:
            try:
                self.store.update_last_command(worker_threadpools=pools)
            except OSError as exc:
                raise StoreWriteError(self.store.path, exc) from exc
        if self.prepare:
            self._submit_prepares()
        else:
            self.ready = {p.instrument_id for p in self.todo}

    def _loop(self) -> None:
        while self.pending or self.inflight or self.prep_futs or self.batch:
            self.sigint.check()
            if self._batch_due():
                self._write_batch()
                continue
            self._submit_runs()
            self._show_progress()
            for f in self._wait_finished():
                self._collect(f)

    # -- submit
    def _submit_prepares(self) -> None:
        """One pre-warm per instrument, sharing the slots (``CALIB_JOBS_ENV``, module docstring)."""
        first: Dict[str, Point] = {}
        for p in self.todo:
            first.setdefault(p.instrument_id, p)
        if CALIB_JOBS_ENV not in self.env:
            self.run_env[CALIB_JOBS_ENV] = "1"
            self.prep_env[CALIB_JOBS_ENV] = str(max(1, self.ex.slots() // len(first)))
        for iid, p in first.items():
            f = self.ex.submit(self.sweep._task("prepare", self.prepare, p, 1, self.prep_env),
                               key=_key("prepare", iid, 1))
            self.prep_futs[f] = iid
        self.log(f"calibrating {len(first)} instrument(s) before their runs ({self.prepare}, "
                 f"{self.prep_env.get(CALIB_JOBS_ENV, 'all usable CPUs')} process(es) each)")

    def _submit_runs(self) -> None:
        """Fill the free slots with the next pending runs whose instrument is ready."""
        slots = self.ex.slots()
        while self.pending and len(self.inflight) + len(self.prep_futs) < slots:
            p = next((q for q in self.pending if q.instrument_id in self.ready), None)
            if p is None:
                break
            self.pending.remove(p)
            self._submit_run(p)

    def _submit_run(self, p: Point) -> None:
        """Submit the next attempt of ``p``, counted in the store first (``note_attempt``)."""
        self.attempts[p.run_id] += 1
        a = self.attempts[p.run_id]
        i = self.index[p.run_id]
        try:
            note_attempt(self.store, i, self.prior[i] + a)
        except OSError as exc:
            n_lost = len(self.batch)
            self.batch.clear()
            raise StoreWriteError(self.store.path, exc, n_lost) from exc
        f = self.ex.submit(self.sweep._task("run", self.cluster.runner, p, a, self.run_env),
                           key=_key("run", p.run_id, a))
        self.inflight[f] = (p, a)

    # -- collect
    def _wait_finished(self) -> List[Any]:
        """The futures that finished within a short wait (at most until the batch is due)."""
        futs = list(self.inflight) + list(self.prep_futs)
        if not futs:
            return []
        wait_s = 0.25 if not self.batch else min(0.25, max(0.0, self._batch_wait()))   # Ctrl-C is seen between waits
        try:
            done, _ = wait(futs, timeout=wait_s, return_when="FIRST_COMPLETED")
        except TimeoutError:
            return []
        return done

    def _collect(self, f: Any) -> None:
        if f in self.prep_futs:
            self._prepared(f)
        else:
            self._finished(f)

    def _prepared(self, f: Any) -> None:
        """A pre-warm ended: its instrument's runs may start (a failed one: they calibrate themselves)."""
        iid = self.prep_futs.pop(f)
        out = _result(f)
        self.ready.add(iid)
        self.res.prepared += 1
        if out.outcome != "returned":
            self.log(f"calibration pre-warm of instrument {iid} failed ({out.error}); "
                     "its runs calibrate themselves")

    def _finished(self, f: Any) -> None:
        """A run ended: retried if its process died (attempts left), else added to the batch."""
        p, a = self.inflight.pop(f)
        out = _result(f)
        if out.outcome == "crashed" and a < self.max_attempts:
            self._retry(p, a, out)
            return
        rec = self.sweep._record_of(self.store, p, out, a)
        meta = {"host": out.host, "worker": out.worker,
                "start_time": out.start_time, "end_time": out.end_time,
                "run_wall_s": out.wall_s, "attempts": self.prior[self.index[p.run_id]] + a,
                "traceback": out.traceback, "code_version": self.version}
        if not self.batch:
            self.batch_t0 = time.monotonic()
        # a record the store cannot hold is stored failed by write_runs
        self.batch.append((p, rec, meta))

    def _retry(self, p: Point, a: int, out: TaskResult) -> None:
        self.res.retries += 1
        self.log(f"run {p.run_id} ({p.label}): {out.error}; retrying "
                 f"(attempt {a + 1} of {self.max_attempts})")
        self.pending.appendleft(p)

    # -- write
    def _batch_wait(self) -> float:
        """Seconds the current batch may still wait before it is written."""
        limit = min(BATCH_S, max(BATCH_MIN_S, BATCH_WRITE_FACTOR * self.write_s))
        return limit - (time.monotonic() - self.batch_t0)

    def _batch_due(self) -> bool:
        """A batch is written when full, when it has waited long enough, or when nothing else
        is left to wait for."""
        return bool(self.batch) and (len(self.batch) >= BATCH_RUNS or self._batch_wait() <= 0
                                     or not (self.pending or self.inflight or self.prep_futs))

    def _write_batch(self) -> None:
        """Write the batch (status last); an OSError stops the sweep (runs stay not done)."""
        if not self.batch:
            return
        items = [(self.index[p.run_id], rec, meta) for p, rec, meta in self.batch]
        t0 = time.monotonic()
        try:
            statuses = self.store.write_runs(items)
            self.write_s = time.monotonic() - t0
        except OSError as exc:
            n_lost = len(self.batch)
            self.batch.clear()
            raise StoreWriteError(self.store.path, exc, n_lost) from exc
        for (p, rec, meta), status in zip(self.batch, statuses):
            self._stored(p, rec, meta, status)
        self.bar.update(len(self.batch))
        self.batch.clear()

    def _stored(self, p: Point, rec: Any, meta: Mapping[str, Any], status: str) -> None:
        """Count a written run, say why when it is not ok, and print its progress line."""
        res = self.res
        res.stored += 1
        self.eta.finished(p.run_id)
        res.counts[status] = res.counts.get(status, 0) + 1
        if status != rrec.STATUS_OK:
            reason = str(rec["reason"].values) if "reason" in rec else ""
            self.log(f"run {p.run_id} ({p.label}): {status}: {reason[:200]}")
        if self.lines:
            self.lines.finished(res, p, status, meta["run_wall_s"], len(self.inflight), len(self.prep_futs))

    # -- progress and failures
    def _show_progress(self) -> None:
        _postfix(self.bar, self.res, len(self.inflight), len(self.prep_futs), self.eta)
        if self.lines:
            self.lines.tick(self.res, len(self.inflight), len(self.prep_futs))

    def _cancel(self) -> None:
        try:
            self.ex.client.cancel(list(self.inflight) + list(self.prep_futs))
        except Exception as exc:   # the cluster is being torn down anyway
            _log.debug("cancelling the runs in flight: %s", exc)

    def _interrupted(self) -> None:
        """Ctrl-C: quiet Dask's shutdown, cancel the runs in flight, keep the finished runs."""
        self.res.interrupted = True
        for name in ("distributed", "tornado", "asyncio"):   # Dask's own shutdown noise (a
            logging.getLogger(name).setLevel(logging.CRITICAL)   # second Ctrl-C inside sync())
        self._cancel()
        try:
            self._write_batch()            # the runs that finished are kept
        except Exception as exc:   # noqa: BLE001 - interrupted anyway; the runs stay not done
            self.log(f"could not write the last finished runs: {type(exc).__name__}: {exc}")


def expected_cost(p: Point) -> float:
    """Relative expected wall time of a run, for the submission order: its frames
    (``duration_s * xao.rate_hz``) times ``seeing * airmass**0.6`` (proportional to 1 / r0 on
    the line of sight: the strong-turbulence runs stay on the modulated pyramid (the R-WFS gate)
    or re-acquire on it, which costs several times a frame; measured: ``docs/findings/executor.md``).
    Missing keys count 1."""
    c = p.config
    try:
        frames = duration_s(c) * float(c["xao"]["rate_hz"])
    except (KeyError, TypeError, ValueError):
        frames = 1.0
    try:
        turb = float(c["condition"]["seeing_arcsec"]) * float(c["airmass"]) ** 0.6
    except (KeyError, TypeError, ValueError):
        turb = 1.0
    return frames * turb


def longest_first(points: List[Point]) -> List[Point]:
    """``points`` by decreasing :func:`expected_cost` (stable: equal costs keep the grid order).
    Submitting the longest runs first keeps them from making a tail on an otherwise idle
    cluster at the end of a sweep (longest-processing-time-first scheduling)."""
    return sorted(points, key=lambda p: -expected_cost(p))


def _worker_threadpools(client: Any) -> Dict[str, Any]:
    """BLAS/LAPACK builds and thread counts of every worker ({} when they cannot be asked)."""
    try:
        return dict(client.run(threadpools, wait=True))
    except Exception:
        return {}


def _key(kind: str, ident: str, attempt: int) -> str:
    # Unique per submission: Dask hands back the result of a key it still holds, so a key
    # reused by a later sweep in the same process (a notebook, tests) would get a stale run.
    return f"{kind}-{ident}-{attempt}-{uuid.uuid4().hex[:12]}"


def _failed_record(status: str, reason: str, wavelengths_m: Sequence[float]):
    with warnings.catch_warnings():   # record.make_record averages all-NaN couplings
        warnings.simplefilter("ignore", RuntimeWarning)
        return rrec.failed_record(status, reason, wavelengths_m)


def _result(fut: Any) -> TaskResult:
    try:
        out = fut.result()
        return out if isinstance(out, TaskResult) else TaskResult("crashed", error=f"task returned {out!r}")
    except KilledWorker as exc:
        return TaskResult("crashed", error=f"its worker died ({type(exc).__name__}: {exc})")
    except Exception as exc:   # lost worker, cancelled, comm error: worth a retry
        return TaskResult("crashed", error=f"task failed: {type(exc).__name__}: {exc}")


def _duration(s: float) -> str:
    s = max(0.0, float(s))
    if s < 60:
        return f"{s:.0f}s"
    if s < 3600:
        return f"{int(s // 60)}m{int(s % 60):02d}s"
    return f"{int(s // 3600)}h{int(s % 3600 // 60):02d}m"


class _CostEta:
    """ETA of a sweep: the elapsed time scaled by the :func:`expected_cost` still to run over that
    of the finished runs (``costs``, by run id; without them, by run count). The longest runs go
    first, so a count-based ETA would be far too long early in the sweep."""

    def __init__(self, total: int, costs: Optional[Dict[str, float]] = None) -> None:
        self.total = total
        self.t0 = time.monotonic()
        self.done = 0
        self.costs = dict(costs or {})
        self.cost_total = sum(self.costs.values())
        self.cost_done = 0.0

    def finished(self, run_id: str) -> None:
        self.done += 1
        self.cost_done += self.costs.get(run_id, 0.0)

    def eta_s(self, elapsed_s: Optional[float] = None) -> Optional[float]:
        """Seconds still to go (None before the first run or after the last)."""
        if not 0 < self.done < self.total:
            return None
        el = time.monotonic() - self.t0 if elapsed_s is None else elapsed_s
        if self.costs and self.cost_done > 0:
            return el * max(self.cost_total - self.cost_done, 0.0) / self.cost_done
        return el / self.done * (self.total - self.done)


class _ProgressLines:
    """Progress for batch logs (no TTY): a line per finished run, and a line every
    ``heartbeat_s`` while nothing finishes (calibration, long runs); the counts, the elapsed time
    and the ETA are ``eta``'s (the sweep tells it of each finished run)."""

    def __init__(self, eta: _CostEta, log: Callable[[str], None], heartbeat_s: float = 60.0) -> None:
        self.eta, self.total, self.log, self.heartbeat_s = eta, eta.total, log, heartbeat_s
        self.last = time.monotonic()

    def _counts(self, res: SweepResult, running: int, calibrating: int) -> str:
        c = res.counts
        parts = [f"{self.eta.done}/{self.total} done", f"{c.get('ok', 0)} ok"]
        for k in ("failed", "diverged"):
            if c.get(k):
                parts.append(f"{c[k]} {k}")
        parts.append(f"{running} running")
        if calibrating:
            parts.append(f"{calibrating} calibrating")
        el = time.monotonic() - self.eta.t0
        parts.append(f"elapsed {_duration(el)}")
        left = self.eta.eta_s(el)
        if left is not None:
            parts.append(f"ETA {_duration(left)}")
        return ", ".join(parts)

    def finished(self, res: SweepResult, p: Point, status: str, wall_s: float, running: int,
                 calibrating: int) -> None:
        self.last = time.monotonic()
        wall = f" in {wall_s:.1f} s" if wall_s == wall_s else ""
        self.log(f"[{self.eta.done}/{self.total}] {status} {p.label}{wall}; {self._counts(res, running, calibrating)}")

    def tick(self, res: SweepResult, running: int, calibrating: int) -> None:
        if time.monotonic() - self.last >= self.heartbeat_s:
            self.last = time.monotonic()
            what = " (calibration: minutes at paper fidelity)" if calibrating else ""
            self.log(f"progress: {self._counts(res, running, calibrating)}{what}")


class _NoBar:
    def update(self, n: int = 1) -> None:
        pass

    def set_postfix(self, *a: Any, **k: Any) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int, desc: str, enabled: bool):
    if not enabled:
        return _NoBar()
    # tqdm's own remaining time counts runs; the postfix carries the cost-weighted ETA (_CostEta)
    return tqdm(total=total, desc=desc, unit="run", dynamic_ncols=True,
                bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")


def _postfix(bar: Any, res: SweepResult, running: int, calibrating: int,
             eta: Optional[_CostEta] = None) -> None:
    post = {"ok": res.counts.get("ok", 0), "failed": res.counts.get("failed", 0),
            "diverged": res.counts.get("diverged", 0), "running": running}
    if calibrating:
        post["calibrating"] = calibrating
    if res.retries:
        post["retried"] = res.retries
    left = eta.eta_s() if eta is not None else None
    if left is not None:
        post["ETA"] = _duration(left)
    bar.set_postfix(post, refresh=False)


def sweep(overrides: Sequence[str] = (), *, extend: bool = False, retry_failed: bool = False,
          client: Any = None, progress: bool = False,
          log: Optional[Callable[[str], None]] = None) -> SweepResult:
    """Plan and run a sweep (the library form of ``ristretto-grid sweep``)."""
    return Sweep(overrides, extend=extend, retry_failed=retry_failed).run(client=client, progress=progress, log=log)
