"""What a comparison found (dataclasses: runs, status changes, changes beyond tolerance,
deviations, seed-ensemble changes, the :class:`Comparison` with its verdict and summary) and
the number formatting of its messages."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Tuple

from ..tolerances import Tolerances


@dataclass
class RunRef:
    run_id: str
    label: str
    status: str
    reason: str = ""


@dataclass
class StatusChange:
    new: RunRef
    base: RunRef


@dataclass
class VarChange:
    """A compared variable of a matched ok pair that differs beyond its tolerance."""
    run_id: str
    label: str
    variable: str
    element: str          # where the worst element is ("" for a scalar)
    base: float
    new: float
    limit: float          # the tolerance at that element
    n_bad: int            # elements beyond tolerance
    n_elements: int
    regressed: bool       # False for a seed-ensemble member (the ensemble mean decides)

    @property
    def rel(self) -> float:
        return _rel(self.new, self.base)


@dataclass
class Deviation:
    """Largest deviation of a variable over the matched ok pairs (in units of its tolerance)."""
    variable: str
    run_id: str
    label: str
    element: str
    base: float
    new: float
    ratio: float          # |new - base| / limit (inf for a NaN on one side only)
    n_runs_differ: int    # runs not bit-identical in this variable


@dataclass
class EnsembleChange:
    key: str
    label: str
    variable: str
    element: str
    n_new: int
    n_base: int
    mean_new: float
    mean_base: float
    se: float             # combined standard error of the difference
    limit: float
    regressed: bool

    @property
    def n_se(self) -> float:
        d = abs(self.mean_new - self.mean_base)
        return d / self.se if self.se > 0 else (0.0 if d == 0 else math.inf)


@dataclass
class SeedChange:
    """A seed-ensemble member whose run number (one per variable: :func:`analysis.compare._run_scalar`)
    differs from the same seed's in the baseline beyond the variable's tolerance."""
    run_id: str
    label: str            # the member's grid point, seed included
    ensemble: str         # the ensemble's grid point (seed left out)
    variable: str
    element: str          # what the run number is (" (mean of outer fibers, wavelengths)" ...)
    base: float
    new: float
    limit: float

    @property
    def rel(self) -> float:
        return _rel(self.new, self.base)


@dataclass
class InvalidValue:
    """Values no ok run can have: NaN where the same config computed a number, infinite, or outside the
    variable's physical bounds (a regression whatever the baseline)."""
    run_id: str
    label: str
    variable: str
    element: str          # the first bad element ("" for a scalar)
    value: float
    why: str              # "NaN", "inf", "outside [0, 1]" ...
    n_bad: int
    n_elements: int
    baseline: bool = False   # found in the baseline store (a note, not a regression)

    def text(self) -> str:
        n = f", {self.n_bad}/{self.n_elements} elements" if self.n_elements > 1 else ""
        return f"{self.variable}{self.element} = {_fmt(self.value)} ({self.why}{n}) in ok run {self.run_id} ({self.label})"


@dataclass
class Comparison:
    new_path: str
    base_path: str
    match: str
    tolerances: Tolerances
    exact: bool = False
    matched: List[Tuple[str, str]] = field(default_factory=list)     # (new run id, base run id)
    identical: List[str] = field(default_factory=list)               # new run ids, bit-identical
    within: List[str] = field(default_factory=list)                  # new run ids, differ within tolerance
    missing: List[RunRef] = field(default_factory=list)
    added: List[RunRef] = field(default_factory=list)
    renamed: List[Tuple[RunRef, RunRef, List[str]]] = field(default_factory=list)   # (new, base, diffs)
    status_changes: List[StatusChange] = field(default_factory=list)
    changes: List[VarChange] = field(default_factory=list)
    deviations: List[Deviation] = field(default_factory=list)
    ensembles: List[EnsembleChange] = field(default_factory=list)
    seed_changes: List[SeedChange] = field(default_factory=list)    # members beyond tolerance, seed by seed
    n_paired: int = 0                                                # members compared seed by seed
    seed_worst: Tuple[float, str] = (0.0, "")                        # largest |new - base| / tolerance, variable
    invalid: List[InvalidValue] = field(default_factory=list)        # impossible values (new store, baseline)
    n_ensembles: int = 0
    compared: List[str] = field(default_factory=list)
    not_compared: List[str] = field(default_factory=list)
    store_problems: List[str] = field(default_factory=list)          # structure differences (regressions)
    notes: List[str] = field(default_factory=list)
    info: Dict[str, Dict[str, Any]] = field(default_factory=dict)   # "new"/"base" -> store facts
    ratios: Dict[str, Dict[str, float]] = field(default_factory=dict)  # variable -> new id -> worst |d|/limit

    # -- verdict
    @property
    def regressions(self) -> List[str]:
        out = list(self.store_problems)
        out += [f"invalid value: {v.text()}" for v in self.invalid if not v.baseline]
        out += [f"missing run {r.run_id} ({r.label})" for r in self.missing]
        out += [f"status {s.base.status} -> {s.new.status}: {s.new.run_id} ({s.new.label})"
                for s in self.status_changes]
        out += [f"{c.variable}{c.element} of {c.run_id} ({c.label}): {_fmt(c.base)} -> {_fmt(c.new)} "
                f"({_pct(c.rel)}, tolerance {_fmt(c.limit)})" for c in self.changes if c.regressed]
        out += [f"seed-ensemble mean {e.variable}{e.element} at {e.label}: {_fmt(e.mean_base)} -> "
                f"{_fmt(e.mean_new)} ({_nse(e.n_se)} standard errors, tolerance {_fmt(e.limit)})"
                for e in self.ensembles if e.regressed]
        out += [f"seed-ensemble member {c.variable}{c.element} of {c.run_id} ({c.label}): {_fmt(c.base)} -> "
                f"{_fmt(c.new)} ({_pct(c.rel)}, tolerance {_fmt(c.limit)}) against the same seed in the baseline"
                for c in self.seed_changes]
        if self.exact:
            out += [f"not bit-identical (exact): {r}" for r in self.within]
            out += [f"not bit-identical (exact): {c.run_id} {c.variable}" for c in self.changes if not c.regressed]
        return out

    @property
    def regressed(self) -> bool:
        return bool(self.regressions)

    # -- text
    def summary(self) -> str:
        n_changed = len({c.run_id for c in self.changes})
        lines = [
            f"compare {self.new_path}",
            f"   with {self.base_path}  (runs matched by {self.match})",
            f"matched {len(self.matched)} runs: {len(self.identical)} bit-identical, {len(self.within)} within "
            f"tolerance, {n_changed} beyond tolerance; {len(self.status_changes)} status changes",
            f"missing {len(self.missing)} (in the baseline only), new {len(self.added)} (in the new store only)",
        ]
        if self.n_ensembles:
            paired = (f"; {self.n_paired} members seed by seed, {len({c.run_id for c in self.seed_changes})} "
                      f"beyond tolerance (largest {self.seed_text()})" if self.tolerances.paired
                      else "; seed by seed: off (ensemble.paired)")
            lines.append(f"seed ensembles: {self.n_ensembles} compared, "
                         f"{len({e.key for e in self.ensembles if e.regressed})} regressed (means){paired}")
        n_inv = [v for v in self.invalid if not v.baseline]
        lines.append(f"sanity: {len({v.run_id for v in n_inv})} ok runs with invalid values "
                     "(NaN, inf, outside physical bounds)")
        lines += [f"note: baseline has an invalid value: {v.text()}" for v in self.invalid if v.baseline]
        lines += [f"note: {n}" for n in self.notes]
        regs = self.regressions
        if regs:
            lines.append(f"REGRESSION ({len(regs)}):")
            lines += [f"  {r}" for r in regs[:40]]
            if len(regs) > 40:
                lines.append(f"  ... and {len(regs) - 40} more (see the report)")
        else:
            lines.append("OK: no regression")
        return "\n".join(lines)

    def seed_text(self) -> str:
        """The largest seed-by-seed difference in units of its tolerance: ``0.75 x tolerance, rho_star``."""
        r, name = self.seed_worst
        return f"{_nse(r, 2)} x tolerance, {name}" if name else "0"

    def to_dict(self) -> Dict[str, Any]:
        """Machine-readable summary (``comparison.json`` of the report)."""
        return {
            "new": self.new_path, "baseline": self.base_path, "match": self.match, "exact": self.exact,
            "regressed": self.regressed, "regressions": self.regressions,
            "matched": len(self.matched), "identical": len(self.identical), "within_tolerance": len(self.within),
            "changed": sorted({c.run_id for c in self.changes}),
            "missing": [r.run_id for r in self.missing], "new_runs": [r.run_id for r in self.added],
            "status_changes": [{"run": s.new.run_id, "label": s.new.label, "baseline": s.base.status,
                                "new": s.new.status} for s in self.status_changes],
            "ensembles": self.n_ensembles, "paired_members": self.n_paired,
            "seed_worst": {"ratio": self.seed_worst[0], "variable": self.seed_worst[1]},
            "seed_changes": sorted({c.run_id for c in self.seed_changes}),
            "invalid": [{"run": v.run_id, "variable": v.variable, "why": v.why, "baseline": v.baseline}
                        for v in self.invalid],
            "compared": self.compared, "not_compared": self.not_compared,
            "tolerances": {k: {"rel": t.rel, "abs": t.abs} for k, t in self.tolerances.variables.items()},
            "stores": self.info,
        }


def _rel(new: float, base: float) -> float:
    if not (math.isfinite(new) and math.isfinite(base)):
        return math.nan
    if base == 0:
        return 0.0 if new == 0 else math.inf
    return (new - base) / abs(base)


def _fmt(v: float) -> str:
    """A value for a message: 4 significant digits, exponent notation outside [1e-3, 1e4)."""
    if v is None or not math.isfinite(float(v)):
        return "NaN" if v is not None and math.isnan(float(v)) else str(v)
    v = float(v)
    return f"{v:.4g}" if 1e-3 <= abs(v) < 1e4 or v == 0 else f"{v:.3e}"


def _pct(r: float) -> str:
    """A relative change for a message: ``+1.23 %``, or beyond +-10000 % (a garbage value)
    three significant digits, ``-1.84e+236 %``, never hundreds of digits."""
    if not math.isfinite(r):
        return "NaN on one side" if math.isnan(r) else "from 0"
    if abs(r) < 100:
        return f"{100 * r:+.2f} %"
    return f"{100 * r:+.3g} %"


def _nse(n: float, digits: int = 1) -> str:
    """A number of standard errors: fixed-point up to 1e4, then exponent notation."""
    if not math.isfinite(n):
        return str(n)
    return f"{n:.{digits}f}" if abs(n) < 1e4 else f"{n:.2e}"
