"""The objective of a design: per-condition seed means of a run metric, weighted over conditions.

For each condition c (weight w_c) the runs of the design over its seeds give the metric's seed
mean m_c and standard error; the objective is ``sum_c w_c log10(m_c) / sum_c w_c`` (the log of
the weighted geometric mean: rho_star spans decades across conditions, and a plain mean would
only see the worst one). The constraint: 0 diverged or failed runs over the seeds and
conditions; a design that breaks it is infeasible whatever its value.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from ..config import run_id
from ..grid.isolation import load_function

#: record variable of each run-metric objective
METRIC_VAR = {"rho_star": "rho_star_mean", "integration_time": "relative_integration_time"}


@dataclass
class RunResult:
    """What the objective reads of one run."""
    condition: str
    seed: int
    status: str
    metrics: Dict[str, float] = field(default_factory=dict)    # record variable -> value
    reason: str = ""


def run_result(ds: Any, condition: str, seed: int) -> RunResult:
    """The :class:`RunResult` of a record (or of one run of a store, selected)."""
    metrics = {}
    for var in METRIC_VAR.values():
        if var in ds:
            metrics[var] = float(np.asarray(ds[var].values))
    reason = str(np.asarray(ds["reason"].values)) if "reason" in ds else ""
    return RunResult(condition, int(seed), str(np.asarray(ds["status"].values)), metrics, reason)


def mean_se(values: Sequence[float]) -> tuple:
    """(mean, standard error (ddof=1; NaN for one value), n) of the finite values."""
    a = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if a.size == 0:
        return math.nan, math.nan, 0
    if a.size == 1:
        return float(a[0]), math.nan, 1
    return float(a.mean()), float(a.std(ddof=1) / math.sqrt(a.size)), int(a.size)


@dataclass
class DesignScore:
    """A design's objective values, its per-condition seed means and the constraint."""
    values: List[float]                 # one per objective (NaN where not computable)
    per_condition: Dict[str, Dict[str, Any]]
    n_failed: int
    n_runs: int
    reasons: List[str]

    @property
    def feasible(self) -> bool:
        return self.n_failed == 0 and all(math.isfinite(v) for v in self.values)

    def attrs(self) -> Dict[str, Any]:
        """JSON-friendly form (kept as the trial's user attributes)."""
        def clean(x: Any) -> Any:
            if isinstance(x, float) and not math.isfinite(x):
                return None
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            return x
        return {"per_condition": clean(self.per_condition), "n_failed": self.n_failed, "n_runs": self.n_runs,
                "reasons": self.reasons[:3]}


def score(results: Sequence[RunResult], objectives: Sequence[str], weights: Mapping[str, float],
          rate_hz: float) -> DesignScore:
    """Score one design from its runs (every condition of ``weights``, every seed)."""
    per: Dict[str, Dict[str, Any]] = {}
    bad = [r for r in results if r.status != "ok"]
    for c in weights:
        rs = [r for r in results if r.condition == c]
        entry: Dict[str, Any] = {"n": len(rs), "n_ok": sum(r.status == "ok" for r in rs),
                                 "seeds": sorted(r.seed for r in rs)}
        for var in METRIC_VAR.values():
            m, se, n = mean_se([r.metrics.get(var, math.nan) for r in rs if r.status == "ok"])
            entry[var] = m
            entry[f"{var}_se"] = se
        per[c] = entry
    wsum = float(sum(weights.values()))
    values = []
    for obj in objectives:
        if obj == "rate_hz":
            values.append(float(rate_hz))
            continue
        var = METRIC_VAR[obj]
        tot = 0.0
        for c, w in weights.items():
            m = per[c][var]
            tot += w * (math.log10(m) if m > 0 and math.isfinite(m) else math.nan)
        values.append(tot / wsum)
    return DesignScore(values, per, len(bad), len(results), [f"{r.condition}/seed {r.seed}: {r.status} {r.reason}"[:200]
                                                              for r in bad])


def _load_result(path: Path) -> Optional[RunResult]:
    try:
        d = json.loads(path.read_text())
        return RunResult(d["condition"], int(d["seed"]), d["status"], dict(d["metrics"]), d.get("reason", ""))
    except (OSError, ValueError, KeyError, TypeError):   # absent or half written: computed again
        return None


def _save_result(path: Path, r: RunResult) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(asdict(r)))
    os.replace(tmp, path)


def objective_on(per_condition: Mapping[str, Mapping[str, Any]], objective: str,
                 weights: Mapping[str, float]) -> float:
    """A run-metric objective recomputed from a design's per-condition seed means on the
    conditions of ``weights`` (to compare stages that ran different conditions)."""
    var = METRIC_VAR[objective]
    tot = 0.0
    for c, w in weights.items():
        m = (per_condition.get(c) or {}).get(var)
        tot += w * (math.log10(m) if m is not None and m > 0 and math.isfinite(m) else math.nan)
    return tot / float(sum(weights.values()))


def evaluate_configs(runner: str, configs: Sequence[Mapping[str, Any]], labels: Sequence[tuple],
                     results_dir: Optional[str] = None, env: Optional[Mapping[str, str]] = None) -> List[RunResult]:
    """:func:`_evaluate` with the environment ``env`` (the client's ``RISTRETTO_*`` variables, as
    a sweep gives its runs: ``grid.isolation.task_env``) set while it runs."""
    old = {k: os.environ.get(k) for k in (env or {})}
    os.environ.update(env or {})
    try:
        return _evaluate(runner, configs, labels, results_dir)
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _evaluate(runner: str, configs: Sequence[Mapping[str, Any]], labels: Sequence[tuple],
              results_dir: Optional[str] = None) -> List[RunResult]:
    """Run ``runner`` (``module:function``, the runner signature of a sweep) on each config in
    this process: the stage-1 task of one trial (the Fourier model takes seconds). An exception
    of the runner is a failed run (the trial is infeasible), not a crash of the search.

    ``results_dir``: each run's result is kept there as ``<run_id>.json`` (written by this
    task, so a task that finishes after its client was killed is not lost), and a run whose
    file exists is read instead of computed: a resumed search, or a design proposed twice,
    never computes a run twice."""
    fn = load_function(runner)
    folder = Path(results_dir) if results_dir else None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    out = []
    for cfg, (cond, seed) in zip(configs, labels):
        path = folder / f"{run_id(dict(cfg))}.json" if folder is not None else None
        kept = _load_result(path) if path is not None else None
        if kept is not None:
            out.append(kept)
            continue
        try:
            r = run_result(fn(dict(cfg)), cond, seed)
        except Exception as exc:   # noqa: BLE001 - a failed run, recorded with its reason
            r = RunResult(cond, int(seed), "failed", {}, f"{type(exc).__name__}: {exc}")
        if path is not None:
            _save_result(path, r)
        out.append(r)
    return out
