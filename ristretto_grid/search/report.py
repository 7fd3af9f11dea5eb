"""The report of a design search, drawn from its Optuna study (``search --report-only``).

``<out>/report.md`` (and ``report.json``): per stage the trials, wall time and best designs;
the best design of each condition with its seed mean ± standard error (the highest stage that
ran it); the Spearman agreement of the stage rankings. Figures: ``pareto.png`` (the objectives
against each other, or rho_star against the loop rate for one objective, the front drawn),
``importances.png`` (Optuna's parameter importances of stage 1, its default evaluator) and ``convergence.png``
(the best objective against the trial number).
"""
from __future__ import annotations

import json
import math
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional

import optuna

from .space import OBJECTIVES, SearchSpec
from .study import feasible_trials, open_storage, open_study, ranked


def _studies(spec: SearchSpec, storage: Any) -> Dict[int, Any]:
    names = {s.study_name for s in optuna.get_all_study_summaries(storage, include_best_trial=False)}
    out = {}
    for stage in (1, 2, 3):
        if f"{spec.name}/stage{stage}" in names:
            out[stage] = open_study(spec, storage, stage)
    return out


def _fmt_pm(m: Optional[float], se: Optional[float]) -> str:
    if m is None or not math.isfinite(m):
        return "-"
    if se is None or not math.isfinite(se):
        return f"{m:.3e}"
    return f"{m:.3e} ± {se:.1e}"


def _design_text(params: Dict[str, Any]) -> str:
    return " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())


def _scored(st: Any) -> List[Any]:
    """The stage's completed trials that hold per-condition results (feasible or not)."""
    states = (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.FAIL)
    return [t for t in st.get_trials(deepcopy=False, states=states) if t.user_attrs.get("per_condition")]


def _infeasible(st: Any) -> List[Any]:
    """Completed trials with a diverged or failed run: listed after the feasible ones, never dropped."""
    return [t for t in _scored(st) if int(t.user_attrs.get("n_failed", 0)) > 0
            or t.state == optuna.trial.TrialState.FAIL]


def _all_ok_at(t: Any, c: str) -> bool:
    """Every run of the trial at condition ``c`` finished ok (a design diverging elsewhere still
    counts at ``c``: the table says per condition what was measured there)."""
    e = (t.user_attrs.get("per_condition", {}) or {}).get(c) or {}
    return e.get("rho_star_mean") is not None and e.get("n_ok") == e.get("n") and bool(e.get("n"))


def _cell(e: Dict[str, Any]) -> str:
    """One condition's cell: mean ± SE, or how many of its runs did not finish ok."""
    n, n_ok = e.get("n"), e.get("n_ok")
    if n and n_ok is not None and n_ok < n:
        bad = f"{n - n_ok}/{n} diverged or failed"
        return bad if not n_ok else f"{_fmt_pm(e.get('rho_star_mean'), e.get('rho_star_mean_se'))} ({bad})"
    return _fmt_pm(e.get("rho_star_mean"), e.get("rho_star_mean_se"))


def summary(spec: SearchSpec, storage: Any) -> Dict[str, Any]:
    """The report's numbers (JSON-friendly)."""
    studies = _studies(spec, storage)
    out: Dict[str, Any] = {"search": spec.name, "objectives": spec.objectives,
                           "conditions": spec.conditions, "stages": {}}
    for stage, st in studies.items():
        trials = st.get_trials(deepcopy=False)
        feas = ranked(feasible_trials(st))
        wall = st.user_attrs.get("stage1_wall_s" if stage == 1 else "wall_s")
        best = []
        for t in feas[:10] + _infeasible(st)[:10]:
            best.append({"trial": t.user_attrs.get("stage1_trial", t.number), "params": t.params,
                         "values": list(t.values) if t.values else [],
                         "feasible": t in feas, "n_failed": int(t.user_attrs.get("n_failed", 0)),
                         "n_runs": t.user_attrs.get("n_runs"), "reasons": t.user_attrs.get("reasons", []),
                         "per_condition": t.user_attrs.get("per_condition", {})})
        out["stages"][stage] = {
            "trials": len(trials), "feasible": len(feasible_trials(st)),
            "failed_or_infeasible": len(trials) - len(feasible_trials(st)),
            "wall_s": wall, "best": best, "spearman_vs_previous": st.user_attrs.get("spearman_vs_previous"),
            "fidelity": spec.settings[f"stage{stage}"]["fidelity"]}
    per_cond: Dict[str, Any] = {}
    for c in spec.conditions:
        failed_higher: set = set()     # designs a higher stage saw fail at c: not taken from a lower one
        for stage in (3, 2, 1):
            st = studies.get(stage)
            if st is None:
                continue
            cands = [t for t in _scored(st) if _all_ok_at(t, c)
                     and t.user_attrs.get("stage1_trial", t.number) not in failed_higher]
            failed_higher |= {t.user_attrs.get("stage1_trial", t.number) for t in _scored(st) if not _all_ok_at(t, c)}
            if not cands:
                continue
            t = min(cands, key=lambda t: t.user_attrs["per_condition"][c]["rho_star_mean"])
            e = t.user_attrs["per_condition"][c]
            per_cond[c] = {"stage": stage, "trial": t.user_attrs.get("stage1_trial", t.number), "params": t.params,
                           "rho_star_mean": e["rho_star_mean"], "rho_star_mean_se": e.get("rho_star_mean_se"),
                           "seeds": e.get("seeds"), "n_ok": e.get("n_ok")}
            break
    out["best_per_condition"] = per_cond
    return out


def _markdown(spec: SearchSpec, s: Dict[str, Any]) -> str:
    lines = [f"# Design search `{spec.name}`", "",
             f"Objectives (minimised): {', '.join(f'{o} ({OBJECTIVES[o]})' for o in spec.objectives)}.",
             f"Conditions (weights): {', '.join(f'{c} {w:g}' for c, w in spec.conditions.items())}; "
             f"fixed overrides: {' '.join(spec.fixed) or '(none)'}.", "",
             "## Stages", "", "| stage | fidelity | trials | feasible | wall [s] | Spearman vs previous stage |",
             "|---|---|---|---|---|---|"]
    for stage, st in s["stages"].items():
        sp = st.get("spearman_vs_previous")
        sp_t = f"{sp['rho']:.2f} (n={sp['n']})" if sp else "-"
        wall = f"{st['wall_s']:.0f}" if st.get("wall_s") is not None else "-"
        lines.append(f"| {stage} | {st['fidelity']} | {st['trials']} | {st['feasible']} | {wall} | {sp_t} |")
    lines += ["", "## Best design per condition (rho_star_mean, seed mean ± standard error; every run at that "
              "condition ok, from the highest stage that ran it)", "",
              "| condition | stage | trial | rho_star_mean | seeds | design |", "|---|---|---|---|---|---|"]
    for c, e in s["best_per_condition"].items():
        lines.append(f"| {c} | {e['stage']} | {e['trial']} | {_fmt_pm(e['rho_star_mean'], e.get('rho_star_mean_se'))} "
                     f"| {len(e.get('seeds') or [])} | {_design_text(e['params'])} |")
    for stage, st in s["stages"].items():
        lines += ["", f"## Stage {stage}: best designs (then the infeasible ones)", "",
                  "| trial | objective | " + " | ".join(spec.conditions) + " | design |",
                  "|---|---|" + "---|" * len(spec.conditions) + "---|"]
        for b in st["best"]:
            pc = b["per_condition"]
            cells = [_cell(pc.get(c) or {}) for c in spec.conditions]
            obj = ", ".join(f"{v:.3f}" for v in b["values"]) or "-"
            if not b.get("feasible", True):
                obj = f"infeasible ({b['n_failed']} of {b.get('n_runs') or '?'} runs diverged or failed)"
            lines.append(f"| {b['trial']} | {obj} | " + " | ".join(cells) + f" | {_design_text(b['params'])} |")
        reasons = sorted({r for b in st["best"] if not b.get("feasible", True) for r in b.get("reasons") or []})
        if reasons:
            lines += ["", "Why: " + "; ".join(reasons[:3])]
    lines += ["", "Figures: `pareto.png`, `importances.png`, `convergence.png`.", ""]
    return "\n".join(lines)


def _pareto_xy(spec: SearchSpec, trials: List[Any]) -> tuple:
    if len(spec.objectives) > 1:
        return ([t.values[0] for t in trials], [t.values[1] for t in trials], spec.objectives[0], spec.objectives[1])
    return ([t.user_attrs.get("rate_hz", math.nan) for t in trials], [t.values[0] for t in trials],
            "xao.rate_hz [Hz]", spec.objectives[0])


def figures(spec: SearchSpec, storage: Any, out: Path) -> List[Path]:
    import matplotlib   # local: the Agg backend is chosen only when figures are drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt   # local: after the backend

    studies = _studies(spec, storage)
    paths: List[Path] = []
    st1 = studies.get(1)
    if st1 is None:
        return paths
    feas = feasible_trials(st1)
    # Pareto front
    fig, ax = plt.subplots(figsize=(6, 4.2))
    if feas:
        x, y, xl, yl = _pareto_xy(spec, feas)
        ax.scatter(x, y, s=10, color="0.6", label="stage 1 (feasible)")
        pts = sorted(zip(x, y))
        front, best = [], math.inf
        for a, b in pts:
            if b < best:
                front.append((a, b))
                best = b
        if front:
            ax.plot(*zip(*front), "o-", color="C3", ms=4, label="Pareto front")
        for stage, mk in ((2, "s"), (3, "D")):
            st = studies.get(stage)
            if st is not None and feasible_trials(st):
                x2, y2, _, _ = _pareto_xy(spec, feasible_trials(st))
                if len(spec.objectives) == 1:
                    x2 = [t.params.get("xao.rate_hz", t.user_attrs.get("rate_hz", math.nan)) for t in feasible_trials(st)]
                ax.scatter(x2, y2, marker=mk, s=30, label=f"stage {stage} (end to end)")
        ax.set_xlabel(xl)
        ax.set_ylabel(yl + (" (log10, weighted)" if yl != "rate_hz" else ""))
        ax.legend(fontsize=8)
    ax.set_title(f"search {spec.name}: Pareto front")
    fig.tight_layout()
    paths.append(out / "pareto.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    # importances
    fig, ax = plt.subplots(figsize=(6, 3.5))
    try:
        with warnings.catch_warnings():   # the evaluator's note that it ranks for low targets: what we want
            warnings.simplefilter("ignore", UserWarning)
            imp = optuna.importance.get_param_importances(st1, target=lambda t: t.values[0]) if len(feas) >= 2 else {}
    except (RuntimeError, ValueError) as exc:   # too few distinct values: said on the figure
        imp = {}
        ax.text(0.5, 0.5, f"no importances: {exc}", ha="center", transform=ax.transAxes, fontsize=8)
    if imp:
        keys = list(imp)[::-1]
        ax.barh(keys, [imp[k] for k in keys], color="C0")
        ax.set_xlabel("importance (stage 1, Optuna's default evaluator)")
    ax.set_title(f"search {spec.name}: parameter importances")
    fig.tight_layout()
    paths.append(out / "importances.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    # convergence
    fig, ax = plt.subplots(figsize=(6, 3.8))
    done = sorted(feas, key=lambda t: t.number)
    if done:
        nums = [t.number for t in done]
        vals = [t.values[0] for t in done]
        run_best = [min(vals[:i + 1]) for i in range(len(vals))]
        ax.plot(nums, vals, ".", color="0.6", ms=4, label="trial")
        ax.step(nums, run_best, where="post", color="C3", label="best so far")
        for stage, mk in ((2, "s"), (3, "D")):
            st = studies.get(stage)
            if st is not None and feasible_trials(st):
                ts = feasible_trials(st)
                ax.scatter([t.user_attrs.get("stage1_trial") for t in ts], [t.values[0] for t in ts], marker=mk,
                           s=30, label=f"stage {stage} (its conditions, at its stage-1 trial)")
        ax.set_xlabel("stage-1 trial")
        ax.set_ylabel(spec.objectives[0] + ("" if spec.objectives[0] == "rate_hz" else " (log10, weighted)"))
        ax.legend(fontsize=8)
    ax.set_title(f"search {spec.name}: convergence")
    fig.tight_layout()
    paths.append(out / "convergence.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def write_report(spec: SearchSpec, journal: Path, out: Path) -> Dict[str, Any]:
    """Write report.md, report.json and the figures of the study in ``journal`` into ``out``."""
    storage = open_storage(journal)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = summary(spec, storage)
    (out / "report.json").write_text(json.dumps(s, indent=1, default=float))
    (out / "report.md").write_text(_markdown(spec, s))
    s["figures"] = [str(p) for p in figures(spec, storage, out)]
    return s
