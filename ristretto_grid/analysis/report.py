"""The report of a comparison: ``report.md``, ``changes.png`` (each run's deviation in units
of the tolerance) and ``comparison.json``."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, List, Mapping, Optional, Sequence

import numpy as np
from matplotlib.figure import Figure

from .results import Comparison, _fmt, _nse, _pct, _rel


def figure(cmp: Comparison):
    """Figure of the changes: per matched run, the worst deviation of every compared variable
    in units of its tolerance (log scale; 1 = the tolerance), status changes marked."""
    runs = [rn for rn, _ in cmp.matched]
    fig = Figure(figsize=(max(6.0, 0.35 * len(runs) + 3), 4.2), layout="constrained")
    ax = fig.subplots()
    ax.set_title("deviation from the baseline per run, in units of the tolerance")
    floor = 1e-3
    x = np.arange(len(runs))
    markers = "osD^v<>phX*"
    for k, name in enumerate(cmp.compared):
        r = cmp.ratios.get(name, {})
        y = np.array([r.get(rn, np.nan) for rn in runs], dtype=float)
        y = np.where(np.isinf(y), 1e3, y)
        ax.plot(x, np.clip(y, floor, None), linestyle="none", marker=markers[k % len(markers)],
                label=name, alpha=0.8)
    changed = {s.new.run_id for s in cmp.status_changes}
    for i, rn in enumerate(runs):
        if rn in changed:
            ax.axvspan(i - 0.45, i + 0.45, color="red", alpha=0.15, lw=0)
    ax.axhline(1.0, color="red", lw=1, ls="--", label="tolerance")
    ax.set_yscale("log")
    ax.set_ylim(floor * 0.7, 2e3)
    ax.set_ylabel("|new - baseline| / tolerance [1]")
    labels = [rn[:8] for rn in runs]
    ax.set_xticks(x, labels, rotation=90, fontsize=7)
    ax.set_xlabel("run (identity); bit-identical at the bottom, red band: status changed")
    if cmp.compared:
        fig.legend(fontsize=7, loc="outside right upper")
    if not runs:
        ax.text(0.5, 0.5, "no matched runs", transform=ax.transAxes, ha="center")
    return fig


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> List[str]:
    esc = lambda s: str(s).replace("|", "\\|").replace("\n", " ")
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(esc(c) for c in r) + " |" for r in rows]
    return out


def markdown(cmp: Comparison, figure_name: Optional[str] = "changes.png") -> str:
    """The Markdown report."""
    regs = cmp.regressions
    L: List[str] = ["# Regression report", ""]
    L.append(f"**{'REGRESSION' if regs else 'OK'}**: " +
             (f"{len(regs)} regressions." if regs else "no regression.") + "")
    L.append("")
    facts = cmp.info
    rows = []
    for key, title in (("path", "store"), ("grid", "grid"), ("code_version", "code version"),
                       ("created", "created"), ("host", "host")):
        rows.append([title, facts["new"].get(key), facts["base"].get(key)])
    rows.append(["runs", *(f"{f['runs']} ({f['ok']} ok, {f['diverged']} diverged, {f['failed']} failed, "
                           f"{f['not_done']} not done)" for f in (facts["new"], facts["base"]))])
    bl = facts["base"].get("baseline")
    if isinstance(bl, Mapping):
        rows.append(["blessed", "", f"by {bl.get('blessed_by')} at {bl.get('blessed_at')} from "
                                    f"{bl.get('source_store')} (code {bl.get('code_version')})"])
    L += _table(["", "new", "baseline"], rows)
    n_changed = len({c.run_id for c in cmp.changes})
    L += ["", "## Summary", "",
          f"- runs matched by `{cmp.match}`: {len(cmp.matched)} ({len(cmp.identical)} bit-identical, "
          f"{len(cmp.within)} within tolerance, {n_changed} beyond tolerance)",
          f"- status changes: {len(cmp.status_changes)}",
          f"- missing (baseline only): {len(cmp.missing)}; new (new store only): {len(cmp.added)}",
          f"- seed ensembles compared: {cmp.n_ensembles}" +
          (f"; {cmp.n_paired} members seed by seed against the same seed of the baseline, "
           f"{len({c.run_id for c in cmp.seed_changes})} beyond tolerance (largest {cmp.seed_text()})"
           if cmp.n_ensembles and cmp.tolerances.paired else ""),
          f"- sanity: {len({v.run_id for v in cmp.invalid if not v.baseline})} ok runs with invalid values "
          "(NaN, inf, outside the physical bounds)"]
    if cmp.exact:
        L.append("- exact mode: any difference is a regression (determinism check)")
    L += [f"- note: {n}" for n in cmp.notes]
    if regs:
        L += ["", "## Regressions", ""] + [f"- {r}" for r in regs]
    if figure_name:
        L += ["", f"![deviation per run in units of the tolerance]({figure_name})"]
    if cmp.status_changes:
        L += ["", "## Status changes", ""]
        L += _table(["run", "grid point", "baseline", "new", "reason (new)"],
                    [[s.new.run_id, s.new.label, s.base.status, s.new.status, s.new.reason[:160] or s.base.reason[:160]]
                     for s in cmp.status_changes])
    if cmp.changes:
        L += ["", "## Changed beyond tolerance", ""]
        L += _table(["run", "grid point", "variable", "worst element", "baseline", "new", "change",
                     "tolerance", "elements beyond", "judged"],
                    [[c.run_id, c.label, c.variable, c.element or "-", _fmt(c.base), _fmt(c.new), _pct(c.rel),
                      _fmt(c.limit), f"{c.n_bad}/{c.n_elements}", "run" if c.regressed else "ensemble mean"]
                     for c in cmp.changes])
    if cmp.ensembles:
        L += ["", "## Seed ensembles", "",
              f"Means over the seeds; regression when the difference exceeds {cmp.tolerances.n_sigma:g} "
              "combined standard errors and the tolerance.", ""]
        L += _table(["grid point", "variable", "element", "seeds new/base", "mean baseline", "mean new",
                     "standard errors", "tolerance", "regressed"],
                    [[e.label, e.variable, e.element or "-", f"{e.n_new}/{e.n_base}", _fmt(e.mean_base),
                      _fmt(e.mean_new), _nse(e.n_se, 2), _fmt(e.limit), "yes" if e.regressed else "no"]
                     for e in cmp.ensembles])
    if cmp.missing:
        L += ["", "## Missing runs (in the baseline, not done in the new store)", ""]
        L += _table(["run", "grid point", "baseline status", "why"],
                    [[r.run_id, r.label, r.status, r.reason[:120] if r.reason == "not done in the new store" else "absent"]
                     for r in cmp.missing])
    if cmp.added:
        L += ["", "## New runs (not in the baseline)", ""]
        L += _table(["run", "grid point", "status"], [[r.run_id, r.label, r.status] for r in cmp.added])
    if cmp.renamed:
        L += ["", "## Identity changed (same grid point, different resolved config)", ""]
        L += _table(["grid point", "baseline run", "new run", "config differences"],
                    [[n.label, b.run_id, n.run_id, "; ".join(d[:6]) + (" ..." if len(d) > 6 else "")]
                     for n, b, d in cmp.renamed])
    if cmp.deviations:
        L += ["", "## Largest deviation per variable (matched ok runs)", ""]
        L += _table(["variable", "runs not bit-identical", "worst run", "grid point", "element", "baseline", "new",
                     "change", "deviation / tolerance"],
                    [[d.variable, d.n_runs_differ, d.run_id, d.label, d.element or "-", _fmt(d.base), _fmt(d.new),
                      _pct(_rel(d.new, d.base)), f"{d.ratio:.3g}"] for d in cmp.deviations])
    L += ["", "## Tolerances", "", f"From {cmp.tolerances.source}.", ""]
    L += _table(["variable", "passes when |new - baseline| <=", "relative", "absolute"],
                [[n, cmp.tolerances.variables[n].formula(), _fmt(cmp.tolerances.variables[n].rel),
                  _fmt(cmp.tolerances.variables[n].abs)] for n in cmp.compared])
    if cmp.not_compared:
        L += ["", "Not compared (no tolerance): " + ", ".join(f"`{n}`" for n in cmp.not_compared) + "."]
    L += ["", "Never compared (timing, bookkeeping): " +
          ", ".join(f"`{n}`" for n in cmp.tolerances.never) + "."]
    return "\n".join(L) + "\n"


def write_report(cmp: Comparison, directory: Any) -> Path:
    """Write ``report.md``, ``changes.png`` and ``comparison.json`` into ``directory``;
    returns the path of the report."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    fig = figure(cmp)
    fig.savefig(d / "changes.png", dpi=110)
    (d / "report.md").write_text(markdown(cmp, "changes.png"))
    (d / "comparison.json").write_text(json.dumps(cmp.to_dict(), indent=2, default=str) + "\n")
    return d / "report.md"
