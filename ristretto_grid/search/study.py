"""A design search: Optuna ask/tell over a search space, in three stages of fidelity.

``Search(overrides).run()`` is what ``ristretto-grid search`` does:

1. **stage 1** screens many designs with ``search.stage1.runner`` (the Fourier model: seconds
   per design): Optuna proposes a design (``ask``), its runs (every condition of the search)
   are one task on the Dask cluster, the score is told back (``tell``); one task per worker
   slot is in flight, so trials run in parallel on the cluster a sweep would use;
2. **stage 2** runs the stage-1 top k designs end to end (``search.stage2``: quick fidelity,
   >= 3 seeds) as one sweep into the results store, each run with the coordinates
   ``search_trial`` (the stage-1 trial of its design) and ``search_stage``; the Spearman rank
   agreement of the stage-1 and stage-2 objectives is kept;
3. **stage 3** runs the best few of stage 2 at paper fidelity, likewise.

Optuna's study (a journal file, ``<name>.optuna.log``, beside the results store
``<name>.zarr``) holds one study per stage; the stage-1 runs' results are kept one file per run
identity in ``<name>.stage1/`` (written by the workers: the folder must be shared with them, as
on a cluster file system). Resuming: the stage-1 trials a killed client left RUNNING are
evaluated again with their own parameters (same trial numbers), and their runs that finished
meanwhile are read, not recomputed (a task still running when the search restarts is computed
again); completed trials are never recomputed, a design proposed twice reuses the first score;
the end-to-end stages are sweeps (the store resumes them) whose Optuna trials are rebuilt from
the store.

Why Optuna's ask/tell and not hydra-optuna-sweeper: the sweeper (1.2) needs optuna < 3, runs
its trials through Hydra's launchers (``--multirun``, not the sweep's Dask cluster and
store), and asks a fresh batch on every start: the trials a killed run left RUNNING are
abandoned and the trial budget starts again, so neither the command line (``search=NAME
[overrides]`` beside ``sweep``) nor resumability would be kept.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import optuna
from distributed import wait
from optuna.storages.journal import JournalFileBackend, JournalStorage
from scipy.stats import spearmanr

from .. import config as rconfig
from ..config import ConfigError
from ..grid.executor import Executor
from ..grid.expand import Axis, Plan, _Composer, coord_name, expand, point_coords, varying_paths
from ..grid.isolation import task_env
from ..grid.lock import StoreLock
from ..grid.store import open_store
from ..grid.sweeper import Sweep
from .objective import DesignScore, RunResult, evaluate_configs, objective_on, run_result, score
from .space import SearchSpec, load

RESULTS_DIR = Path("results")
_log = logging.getLogger(__name__)

#: the search's coordinates of its runs in the results store
TRIAL_COORD, STAGE_COORD = "search_trial", "search_stage"


def journal_path(store: Path) -> Path:
    """Optuna's journal file of the search whose results store is ``store``."""
    store = Path(store)
    stem = store.name[:-len(".zarr")] if store.name.endswith(".zarr") else store.name
    return store.with_name(stem + ".optuna.log")


def open_storage(path: Path) -> Any:
    """Optuna's journal storage in the file ``path`` (appended to; safe for concurrent readers)."""
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return JournalStorage(JournalFileBackend(str(path)))


def make_sampler(spec: SearchSpec, n_existing: int = 0) -> Any:
    """The sampler of ``search.sampler``, seeded with ``search.seed + n_existing`` (the trials the
    study holds already: a resumed search does not propose the first run's designs again)."""
    kind = spec.settings["sampler"]
    seed = int(spec.settings["seed"]) + int(n_existing)
    if kind == "auto":
        kind = "nsga2" if len(spec.objectives) > 1 else "tpe"
    if kind == "tpe":
        return optuna.samplers.TPESampler(seed=seed, multivariate=True)
    if kind == "tpe_independent":
        return optuna.samplers.TPESampler(seed=seed)
    if kind == "nsga2":
        return optuna.samplers.NSGAIISampler(seed=seed)
    if kind == "cmaes":
        return optuna.samplers.CmaEsSampler(seed=seed)
    return optuna.samplers.RandomSampler(seed=seed)


def study_name(spec: SearchSpec, stage: int) -> str:
    return f"{spec.name}/stage{stage}"


def open_study(spec: SearchSpec, storage: Any, stage: int, sampler: Any = None) -> Any:
    """The stage's study (created, or loaded: refused when it holds another search definition)."""
    st = optuna.create_study(study_name=study_name(spec, stage), storage=storage, sampler=sampler,
                             directions=["minimize"] * len(spec.objectives), load_if_exists=True)
    definition = spec.definition()
    old = st.user_attrs.get("definition")
    if old is None:
        st.set_user_attr("definition", definition)
    elif old != definition:
        diff = [k for k in definition if old.get(k) != definition.get(k)]
        raise ConfigError(f"the study {study_name(spec, stage)} beside this store was made with another search "
                          f"definition ({', '.join(diff)} differ): give another store=PATH for this search")
    return st


def feasible_trials(study: Any) -> List[Any]:
    return [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
            if t.user_attrs.get("n_failed", 0) == 0 and all(math.isfinite(v) for v in t.values)]


def _dominates(a: Sequence[float], b: Sequence[float]) -> bool:
    return all(x <= y for x, y in zip(a, b)) and any(x < y for x, y in zip(a, b))


def ranked(trials: Sequence[Any]) -> List[Any]:
    """Feasible trials best first: the Pareto front (by the first objective), then the rest."""
    front = [t for t in trials if not any(_dominates(u.values, t.values) for u in trials)]
    rest = [t for t in trials if t not in front]
    key = lambda t: (t.values[0], t.number)
    return sorted(front, key=key) + sorted(rest, key=key)


def _params_key(params: Dict[str, Any]) -> Tuple:
    return tuple(sorted((k, repr(v)) for k, v in params.items()))


@dataclass
class StageResult:
    stage: int
    trials: int = 0               # trials of the stage in the study (all states)
    computed: int = 0             # trials (stage 1) or runs (stages 2, 3) computed by this call
    reused: int = 0
    wall_s: float = 0.0
    spearman: Optional[float] = None
    spearman_n: int = 0
    designs: List[Dict[str, Any]] = field(default_factory=list)


class Search:
    """A planned search; ``run()`` computes what its study and store do not hold yet."""

    def __init__(self, overrides: Sequence[str] = (), *, results_dir: Path = RESULTS_DIR) -> None:
        self.overrides = list(overrides)
        self.spec = load(self.overrides)
        base = rconfig.to_plain(rconfig.compose(self.spec.execution))
        self.cluster_config = rconfig.cluster_config(base["cluster"])
        store = base["store"]
        self.store_path = Path(store) if store else Path(results_dir) / f"search-{self.spec.name}.zarr"
        self.journal = journal_path(self.store_path)
        #: the stage-1 runs' results, one JSON file per run identity (written by the workers)
        self.stage1_dir = self.journal.with_name(self.journal.name[:-len(".optuna.log")] + ".stage1")
        self._composer: Any = None

    # -- configs
    def design_overrides(self, params: Dict[str, Any]) -> List[str]:
        by_key = {p.key: p for p in self.spec.params}
        return [by_key[k].override(v) for k, v in params.items() if k in by_key]

    def _configs(self, params: Dict[str, Any], fidelity: str, seeds: Sequence[int]) -> Tuple[List[dict], List[tuple]]:
        if self._composer is None:
            self._composer = _Composer()
        configs, labels = [], []
        for c in self.spec.conditions:
            for s in seeds:
                ovs = self.spec.fixed + self.design_overrides(params) + [f"condition={c}", f"seed={s}",
                                                                         f"fidelity={fidelity}"]
                configs.append(self._composer.compose(ovs))
                labels.append((c, int(s)))
        return configs, labels

    def _score(self, results: Sequence[RunResult], config: Dict[str, Any], stage: int = 1) -> DesignScore:
        return score(results, self.spec.objectives, self.spec.stage_conditions(stage), float(config["xao"]["rate_hz"]))

    # -- the search
    def run(self, *, client: Any = None, stages: Sequence[int] = (1, 2, 3),
            log: Optional[Callable[[str], None]] = None) -> List[StageResult]:
        log = log or (lambda s: None)
        self.store_path.parent.mkdir(parents=True, exist_ok=True)
        lock = StoreLock(self.journal.with_name(self.journal.name + "-client"), "ristretto-grid search " + " ".join(self.overrides)).acquire()
        try:
            storage = open_storage(self.journal)
            out = []
            with Executor(self.cluster_config, client=client, log=log) as ex:
                log(ex.dashboard_line())
                if 1 in stages:
                    out.append(self.stage1(ex, storage, log))
                if 2 in stages:
                    out.append(self.end_to_end(ex, storage, 2, log))
                if 3 in stages:
                    out.append(self.end_to_end(ex, storage, 3, log))
            return out
        finally:
            lock.release()

    def stage1(self, ex: Any, storage: Any, log: Callable[[str], None]) -> StageResult:
        """Screen ``stage1.trials`` designs (resuming: see the module docstring)."""
        spec = self.spec
        st1 = spec.settings["stage1"]
        study = open_study(spec, storage, 1)
        study.sampler = make_sampler(spec, len(study.get_trials(deepcopy=False)))
        dists = spec.distributions()
        res = StageResult(1)
        t0 = time.monotonic()
        done_scores: Dict[Tuple, Any] = {}
        for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)):
            done_scores.setdefault(_params_key(t.params), t)
        finished = lambda: sum(t.state.is_finished() for t in study.get_trials(deepcopy=False))
        inflight: Dict[Any, Tuple[int, Dict[str, Any], Dict[str, Any]]] = {}
        resumed = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,))]
        queue: List[Tuple[Any, Dict[str, Any]]] = []
        for t in resumed:
            if set(t.params) == set(dists):
                queue.append((optuna.trial.Trial(study, t._trial_id), dict(t.params)))
            else:   # killed between ask and its parameters: nothing was computed
                study.tell(t.number, state=optuna.trial.TrialState.FAIL)
        if resumed:
            log(f"stage 1: resuming {len(queue)} trial(s) a stopped search left running "
                f"({', '.join(str(t.number) for t, _ in queue)})")
        n_target = int(st1["trials"])
        env = task_env(self.cluster_config)
        slots = (lambda: int(st1["parallel"])) if int(st1["parallel"]) > 0 else ex.slots
        last_line = time.monotonic()
        n_start = finished()

        def submit(trial: Any, params: Dict[str, Any]) -> None:
            key = _params_key(params)
            if key in done_scores:        # proposed before: the same design, the same score
                prev = done_scores[key]
                trial.set_user_attr("same_as", prev.number)
                for k, v in prev.user_attrs.items():
                    if k != "same_as":
                        trial.set_user_attr(k, v)
                trial.set_constraint("failed_runs", float(prev.user_attrs.get("n_failed", 0)))
                study.tell(trial, list(prev.values))
                res.reused += 1
                return
            try:
                configs, labels = self._configs(params, str(st1["fidelity"]), [int(st1["seed"])])
            except ConfigError as exc:    # a combination of values the run schema refuses
                trial.set_user_attr("config_error", str(exc)[:300])
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
                return
            fut = ex.client.submit(evaluate_configs, st1["runner"], configs, labels, str(self.stage1_dir.resolve()),
                                   env, pure=False)
            inflight[fut] = (trial, params, configs[0])

        try:
            while queue or inflight or finished() + len(inflight) < n_target:
                while queue and len(inflight) < slots():
                    submit(*queue.pop(0))
                while not queue and len(inflight) < slots() and finished() + len(inflight) < n_target:
                    trial = study.ask(fixed_distributions=dists)
                    submit(trial, dict(trial.params))
                if not inflight:
                    continue
                try:
                    done, _ = wait(list(inflight), timeout=0.5, return_when="FIRST_COMPLETED")
                except TimeoutError:
                    done = set()
                for f in done:
                    trial, params, cfg = inflight.pop(f)
                    try:
                        results = f.result()
                    except Exception as exc:   # noqa: BLE001 - a lost task: the trial failed, said once
                        log(f"stage 1: trial {trial.number}: task failed ({type(exc).__name__}: {exc})")
                        study.tell(trial, state=optuna.trial.TrialState.FAIL)
                        continue
                    sc = self._score(results, cfg)
                    for k, v in sc.attrs().items():
                        trial.set_user_attr(k, v)
                    trial.set_user_attr("rate_hz", float(cfg["xao"]["rate_hz"]))
                    trial.set_constraint("failed_runs", float(sc.n_failed))
                    if all(math.isfinite(v) for v in sc.values) and (sc.feasible or spec.settings["sampler"] != "cmaes"):
                        study.tell(trial, sc.values)
                        done_scores.setdefault(_params_key(params), study.get_trials(deepcopy=False)[trial.number])
                    else:
                        study.tell(trial, state=optuna.trial.TrialState.FAIL)
                    res.computed += 1
                if time.monotonic() - last_line > 30:
                    last_line = time.monotonic()
                    log(self._progress_line(study, finished(), n_target, t0, finished() - n_start))
        finally:   # a stopped search keeps the wall time it spent (a resume adds to it)
            res.wall_s = time.monotonic() - t0
            study.set_user_attr("stage1_wall_s", float(study.user_attrs.get("stage1_wall_s", 0.0)) + res.wall_s)
        res.trials = len(study.trials)
        log(self._progress_line(study, finished(), n_target, t0, finished() - n_start))
        return res

    def _progress_line(self, study: Any, n: int, total: int, t0: float, n_new: int) -> str:
        feas = feasible_trials(study)
        best = ranked(feas)[0] if feas else None
        el = time.monotonic() - t0
        eta = f", ETA {el / n_new * (total - n):.0f} s" if n_new and n < total else ""
        what = (f"best {best.values[0]:.3f} (trial {best.number})" if best else "no feasible trial yet")
        return f"stage 1: {n}/{total} trials, {len(feas)} feasible, {what}, {el:.0f} s{eta}"

    # -- stages 2 and 3
    def candidates(self, storage: Any, stage: int) -> List[Tuple[int, Dict[str, Any], List[float]]]:
        """(stage-1 trial number, params, previous-stage first objective on this stage's
        conditions) of the designs stage ``stage`` runs, best first."""
        spec = self.spec
        if stage == 2:
            prev = open_study(spec, storage, 1)
            k = int(spec.settings["stage2"]["top_k"])
            choice_keys = [p.key for p in spec.params if p.kind == "choice"]
            diverse = bool(spec.settings["stage2"]["diverse"]) and choice_keys
            out, seen = [], set()
            for t in ranked(feasible_trials(prev)):
                key = (_params_key({c: t.params[c] for c in choice_keys}) if diverse else _params_key(t.params))
                if key in seen:
                    continue
                seen.add(key)
                out.append((t.number, dict(t.params), self._previous(t, stage)))
                if len(out) >= k:
                    break
            return out
        prev = open_study(spec, storage, 2)
        k = int(spec.settings["stage3"]["top"])
        return [(int(t.user_attrs["stage1_trial"]), dict(t.params), self._previous(t, stage))
                for t in ranked(feasible_trials(prev))[:k]]

    def _previous(self, t: Any, stage: int) -> List[float]:
        """The previous stage's objectives of trial ``t``, the run metrics on ``stage``'s conditions."""
        conds = self.spec.stage_conditions(stage)
        pc = t.user_attrs.get("per_condition", {})
        return [v if o == "rate_hz" else objective_on(pc, o, conds) for o, v in zip(self.spec.objectives, t.values)]

    def plan(self, designs: Sequence[Tuple[int, Dict[str, Any], List[float]]], stage: int) -> Any:
        """One sweep plan of every run of ``designs`` at ``stage`` (its fidelity and seeds)."""
        st = self.spec.settings[f"stage{stage}"]
        conds = list(self.spec.stage_conditions(stage))
        seeds = [int(s) for s in st["seeds"]]
        points, coord_names, first = [], {}, None
        for number, params, _ in designs:
            ovs = (self.spec.execution + ["grid=search"] + self.spec.fixed + self.design_overrides(params) +
                   [f"fidelity={st['fidelity']}", f"condition={','.join(conds)}",
                    f"seed={','.join(map(str, seeds))}"])
            p = expand(ovs)
            first = first or p
            coord_names.update(p.coord_names)
            for q in p.points:
                q.coords = {TRIAL_COORD: int(number), STAGE_COORD: int(stage)}
                q.label = f"trial {number} stage {stage} {q.label}"
            points.extend(p.points)
        for key in [p.key for p in self.spec.params] + varying_paths([q.config for q in points]):
            coord_names.setdefault(coord_name(key), key)
        for q in points:
            q.coords = {**point_coords(q.config, coord_names), **q.coords}
        coord_names[TRIAL_COORD] = TRIAL_COORD
        coord_names[STAGE_COORD] = STAGE_COORD
        base = dict(first.base)
        base["store"] = str(self.store_path)
        axes = [Axis((TRIAL_COORD,), tuple((str(n),) for n, _, _ in designs), "search"),
                Axis(("condition",), tuple((c,) for c in conds), "search"),
                Axis(("seed",), tuple((str(s),) for s in seeds), "search")]
        return Plan(grid_name=f"search-{self.spec.name}", axes=axes, fixed=list(self.spec.fixed),
                    execution=list(first.execution), points=points, duplicates=0, base=base,
                    coord_names=coord_names, cube_dims=[STAGE_COORD, TRIAL_COORD, "condition", "seed"],
                    cluster_config=first.cluster_config)

    def end_to_end(self, ex: Any, storage: Any, stage: int, log: Callable[[str], None]) -> StageResult:
        """Run stage ``stage`` (2 or 3) as a sweep into the store; its study is rebuilt from the store."""
        res = StageResult(stage)
        designs = self.candidates(storage, stage)
        if not designs:
            log(f"stage {stage}: no feasible design to run")
            return res
        plan = self.plan(designs, stage)
        t0 = time.monotonic()
        log(f"stage {stage}: {len(designs)} design(s) x {len(self.spec.stage_conditions(stage))} condition(s) x "
            f"{len(self.spec.settings[f'stage{stage}']['seeds'])} seed(s) = {len(plan.points)} runs "
            f"({self.spec.settings[f'stage{stage}']['fidelity']}) -> {self.store_path}")
        sw = Sweep(plan=plan, extend=True)
        sw_res = sw.run(client=ex.client, progress_lines=True, log=log)
        res.computed = sw_res.stored
        res.reused = sw_res.already_done
        res.wall_s = time.monotonic() - t0
        ds = open_store(self.store_path)
        rows = {str(r): i for i, r in enumerate(ds["run"].values)}
        study = open_study(self.spec, storage, stage)
        known = {int(t.user_attrs.get("stage1_trial", -1)) for t in study.get_trials(deepcopy=False)}
        dists = self.spec.distributions()
        by_trial: Dict[int, List[Any]] = {}
        for q in plan.points:
            by_trial.setdefault(int(q.coords[TRIAL_COORD]), []).append(q)
        pairs = []
        for number, params, prev_values in designs:
            pts = by_trial[number]
            results = [run_result(ds.isel(run=rows[q.run_id]), q.config["condition"]["name"], q.config["seed"])
                       for q in pts]
            sc = self._score(results, pts[0].config, stage)
            design = {"stage1_trial": number, "params": params, "values": sc.values, "feasible": sc.feasible,
                      "previous_values": prev_values, **sc.attrs()}
            res.designs.append(design)
            if sc.feasible:
                pairs.append((prev_values[0], sc.values[0]))
            if number in known:
                continue
            attrs = {"stage1_trial": number, "previous_values": prev_values, "run_ids": [q.run_id for q in pts],
                     "rate_hz": float(pts[0].config["xao"]["rate_hz"]), **sc.attrs()}
            ok = all(math.isfinite(v) for v in sc.values)
            study.add_trial(optuna.trial.create_trial(
                params=params, distributions={k: dists[k] for k in params},
                values=sc.values if ok else None, user_attrs=attrs,
                state=optuna.trial.TrialState.COMPLETE if ok else optuna.trial.TrialState.FAIL))
        res.trials = len(study.trials)
        if len(pairs) >= 3:
            rho = float(spearmanr([a for a, _ in pairs], [b for _, b in pairs]).statistic)
            res.spearman, res.spearman_n = rho, len(pairs)
            study.set_user_attr("spearman_vs_previous", {"rho": rho, "n": len(pairs)})
        study.set_user_attr("wall_s", float(study.user_attrs.get("wall_s", 0.0)) + res.wall_s)
        sp = f", Spearman vs stage {stage - 1}: {res.spearman:.2f} over {res.spearman_n} designs" \
            if res.spearman is not None else ""
        log(f"stage {stage}: {res.computed} runs computed, {res.reused} already stored, {res.wall_s:.0f} s{sp}")
        return res
