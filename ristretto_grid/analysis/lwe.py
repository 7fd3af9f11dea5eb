"""The low-wind-effect comparison: rho_star with and without the LWE per grid point.

Reads a store of ``conf/grid/lwe.yaml`` (LWE off / petal / cooling x conditions, the no-atmosphere
LWE-only points x loop rates x B-WFS types) or ``conf/grid/lwe_bwfs.yaml`` (the B-WFS variants: modes
it takes, hand-over gate off), or any store whose runs differ in those keys.

A **grid point** is the set of runs that share every run coordinate except the seed and the LWE mode
(``lwe.name``); its **panel** is the condition, or ``no atmosphere`` for ``atmosphere.enabled=false``.
Per point and LWE mode: rho_star (the mean over the 6 outer fibers and the science wavelengths,
:func:`ristretto_grid.analysis.tables.runs_frame`, a fraction of the star's light) over the ``ok``
runs, mean and standard error ``std(ddof=1) / sqrt(n)`` (no SE from a single run), ``n ok / n runs``
and the number of ``diverged`` runs.

The B-WFS **type** of a run is ``xao.bwfs.type`` with the Zernike phase shift (``Zernike pi/8``,
``Zernike pi/2``, ``pyramid``); its **variant** adds the modes it takes (``xao.bwfs.last_mode``) and
the hand-over gate (``xao.bwfs.min_optical_gain``; ``gate off`` = 0) where these differ in the
store. A key that is not a run coordinate (the same for every run) is read from the runs' stored
configs (``config_yaml``), else its schema default.

``lwe_figure(ds)``: one panel per condition, x = loop rate, colour = LWE mode, marker = B-WFS
variant, mean ± SE; a red cross marks a point with diverged runs (at its mean, or at the panel's
top when no run is ok). ``lwe_table(ds)``: the same numbers as Markdown, and the diverged runs
per B-WFS type and gate setting. ``lwe_report(ds, out)`` / ``pipelines/lwe_report STORE [OUT]``
write ``lwe.png`` and ``lwe.md``; for a store of the amplitude scan (conf/grid/lwe_scan*.yaml) it
writes ``lwe_scan.png`` and ``lwe_scan.md`` instead (:mod:`.lwe_scan`), for a store of the B-WFS types
(conf/grid/lwe_sensors.yaml) ``lwe_sensors.png`` and ``lwe_sensors.md`` (:mod:`.lwe_sensors`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple
import argparse
import sys

import numpy as np
from matplotlib.lines import Line2D
from matplotlib.transforms import blended_transform_factory

from .. import record as rrec
from ..grid.expand import coord_name
from ..grid.store import open_store
from .figures import _colors
from .lwe_scan import bwfs_type_label, config_values, gate_label, is_scan, scan_report
from .lwe_sensors import is_sensors, sensor_report
from .tables import mean_se, run_coord_names, runs_frame, statuses

#: LWE modes in display order (conf/lwe/*.yaml); others follow alphabetically.
LWE_ORDER = ("disabled", "petal", "smooth", "cooling")
LWE_LABEL = {"disabled": "LWE off", "petal": "petal", "smooth": "smooth", "cooling": "local cooling"}
NO_ATMOSPHERE = "no atmosphere"

#: Config keys read per run (coordinate if swept, else the stored config, else the default).
_KEYS = {"lwe": ("lwe.name", "disabled"),
         "atmosphere_enabled": ("atmosphere.enabled", True),
         "bwfs_enabled": ("xao.bwfs.enabled", True),
         "bwfs_type": ("xao.bwfs.type", "zernike"),
         "phase": ("xao.bwfs.phase_shift_rad", math.pi / 8),
         "last_mode": ("xao.bwfs.last_mode", 100),
         "first_mode": ("xao.bwfs.first_mode", 1),
         "gate": ("xao.bwfs.min_optical_gain", 0.3)}


@dataclass
class Cell:
    """rho_star of one grid point and LWE mode over its seeds."""

    mean: float
    se: float                      # NaN with fewer than 2 ok runs
    n_ok: int
    n_runs: int
    n_diverged: int
    seeds: List[int] = field(default_factory=list)


@dataclass
class LwePoint:
    """One grid point (every run coordinate but the seed and the LWE mode) and its cells."""

    coords: Dict[str, Any]
    panel: str
    rate_hz: float
    bwfs_type: str
    gate: float
    variant: str
    cells: Dict[str, Cell]


def run_values(ds: Any) -> Dict[str, List[Any]]:
    """Per run, the values of :data:`_KEYS` (coordinate, else stored config, else default)."""
    out = config_values(ds, _KEYS, coords={"lwe": "lwe"})   # a group axis: its name
    out["lwe"] = [str(v) for v in out["lwe"]]
    out["atmosphere_enabled"] = [_truth(v) for v in out["atmosphere_enabled"]]
    out["bwfs_enabled"] = [_truth(v) for v in out["bwfs_enabled"]]
    for k in ("phase", "gate"):
        out[k] = [float(v) for v in out[k]]
    for k in ("last_mode", "first_mode"):
        out[k] = [int(v) for v in out[k]]
    return out


def _truth(v: Any) -> bool:
    s = str(v).strip().lower()
    if s in ("true", "1", "1.0"):
        return True
    if s in ("false", "0", "0.0"):
        return False
    raise ValueError(f"not a boolean: {v!r}")


def _lwe_sort(names: Sequence[str]) -> List[str]:
    names = sorted(set(names))
    return [n for n in LWE_ORDER if n in names] + [n for n in names if n not in LWE_ORDER]


def _cell(values: Sequence[float], statuses: Sequence[str], seeds: Sequence[int]) -> Cell:
    mean, se, n = mean_se([v for v, s in zip(values, statuses) if s == rrec.STATUS_OK])
    return Cell(mean, se, n, len(statuses), sum(s == rrec.STATUS_DIVERGED for s in statuses), sorted(seeds))


def lwe_points(ds: Any) -> List[LwePoint]:
    """The grid points of a store with their cells per LWE mode, in store order."""
    frame = runs_frame(ds)
    v = run_values(ds)
    n = ds.sizes["run"]
    skip = {"seed", coord_name("lwe.name"), "lwe"}
    cols = [c for c in run_coord_names(ds) if c not in skip]
    colvals = {c: np.asarray(ds[c].values).tolist() for c in cols}
    seeds = [int(s) for s in np.asarray(ds["seed"].values).tolist()] if "seed" in ds.coords else [0] * n
    rho = np.asarray(frame["rho_star"].values, dtype=float)
    status = [str(s) for s in frame["status"].tolist()]
    vary_modes = len(set(zip(v["first_mode"], v["last_mode"]))) > 1
    vary_gate = len(set(v["gate"])) > 1
    groups: Dict[tuple, List[int]] = {}
    for i in range(n):
        groups.setdefault(tuple(colvals[c][i] for c in cols), []).append(i)
    out = []
    for key, idx in groups.items():
        i0 = idx[0]
        kind = bwfs_type_label(v["bwfs_type"][i0], v["phase"][i0], v["bwfs_enabled"][i0])
        variant = kind
        if vary_modes:
            variant += f", modes {v['first_mode'][i0]}-{v['last_mode'][i0]}"
        if vary_gate:
            variant += f", {gate_label(v['gate'][i0])}"
        if v["atmosphere_enabled"][i0]:
            panel = str(colvals["condition"][i0]) if "condition" in colvals else "atmosphere"
        else:
            panel = NO_ATMOSPHERE
        rate = float(colvals["rate_hz"][i0]) if "rate_hz" in colvals else math.nan
        cells = {}
        for mode in _lwe_sort([v["lwe"][i] for i in idx]):
            sel = [i for i in idx if v["lwe"][i] == mode]
            cells[mode] = _cell([rho[i] for i in sel], [status[i] for i in sel], [seeds[i] for i in sel])
        out.append(LwePoint(dict(zip(cols, key)), panel, rate, kind, float(v["gate"][i0]), variant, cells))
    return out


def divergence_counts(ds: Any) -> Dict[Tuple[str, float], Dict[str, int]]:
    """Per (B-WFS type, gate) in sorted order: ``runs``, ``ok``, ``diverged``, ``failed`` (runs not
    done count in ``runs`` only)."""
    v = run_values(ds)
    status = [str(s) for s in statuses(ds)]
    out: Dict[Tuple[str, float], Dict[str, int]] = {}
    for i, s in enumerate(status):
        k = (bwfs_type_label(v["bwfs_type"][i], v["phase"][i], v["bwfs_enabled"][i]), float(v["gate"][i]))
        c = out.setdefault(k, {"runs": 0, "ok": 0, "diverged": 0, "failed": 0})
        c["runs"] += 1
        if s in (rrec.STATUS_OK, rrec.STATUS_DIVERGED, rrec.STATUS_FAILED):
            c[s] += 1
    return dict(sorted(out.items(), key=lambda kv: (kv[0][0], -kv[0][1])))


def _panels(points: Sequence[LwePoint]) -> List[str]:
    seeing: Dict[str, float] = {}
    for p in points:
        seeing.setdefault(p.panel, float(p.coords.get("seeing_arcsec", math.nan)))
    named = sorted((k for k in seeing if k != NO_ATMOSPHERE),
                   key=lambda k: (seeing[k] if np.isfinite(seeing[k]) else math.inf, k))
    return named + ([NO_ATMOSPHERE] if NO_ATMOSPHERE in seeing else [])


def _fmt_cell(c: Optional[Cell]) -> str:
    if c is None:
        return "-"
    if c.n_ok == 0:
        s = "-"
    elif np.isfinite(c.se):
        s = f"{c.mean:.3e} ± {c.se:.2e}"
    else:
        s = f"{c.mean:.3e}"
    return f"{s} ({c.n_ok}/{c.n_runs})"


def lwe_table(ds: Any) -> str:
    """Markdown: rho_star per grid point and LWE mode (mean ± SE over the ok runs, n ok / n runs, the
    diverged runs of the point), then the diverged runs per B-WFS type and gate setting."""
    points = lwe_points(ds)
    if not points:
        return "(no run in the store)"
    modes = _lwe_sort([m for p in points for m in p.cells])
    order = {name: i for i, name in enumerate(_panels(points))}
    pts = sorted(points, key=lambda p: (order[p.panel], p.rate_hz, p.variant))
    head = (["condition", "rate [kHz]", "B-WFS"] + [f"rho_star, {LWE_LABEL.get(m, m)}" for m in modes]
            + ["diverged"])
    lines = ["rho_star: outer fibers and science wavelengths, mean ± standard error over the ok runs "
             "(sample std, ddof=1, / sqrt(n)); (n ok / n runs).", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in pts:
        rate = f"{p.rate_hz / 1e3:g}" if np.isfinite(p.rate_hz) else "-"
        row = [p.panel, rate, p.variant] + [_fmt_cell(p.cells.get(m)) for m in modes]
        row.append(str(sum(c.n_diverged for c in p.cells.values())))
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Diverged runs per B-WFS type and hand-over gate (`xao.bwfs.min_optical_gain`; 0 = off):", "",
              "| B-WFS | gate | runs | ok | diverged | failed |", "|---|---|---|---|---|---|"]
    for (kind, gate), c in divergence_counts(ds).items():
        lines.append(f"| {kind} | {gate_label(gate)} | {c['runs']} | {c['ok']} | {c['diverged']} | {c['failed']} |")
    return "\n".join(lines)


_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "<", ">", "h", "*", "p")


def lwe_figure(ds: Any):
    """rho_star with and without the LWE (module docstring); a matplotlib Figure."""
    import matplotlib  # local: selects the Agg backend, and only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: selects the Agg backend, and only when a figure is drawn

    points = lwe_points(ds)
    panels = _panels(points) or ["(no run)"]
    modes = _lwe_sort([m for p in points for m in p.cells])
    variants = sorted({p.variant for p in points})
    colors = dict(zip(modes, _colors(len(modes))))
    markers = {v: _MARKERS[i % len(_MARKERS)] for i, v in enumerate(variants)}
    rates = sorted({p.rate_hz / 1e3 for p in points if np.isfinite(p.rate_hz)})
    spacing = min(np.diff(rates)) if len(rates) > 1 else 1.0
    n_slots = max(1, len(modes) * len(variants))
    step = 0.7 * spacing / n_slots
    fig, axes = plt.subplots(1, len(panels), figsize=(4.4 * len(panels) + 2.6, 4.0), squeeze=False,
                             layout="constrained")
    any_div = False
    for ax, panel in zip(axes[0], panels):
        tr = blended_transform_factory(ax.transData, ax.transAxes)
        finite = []
        for p in (q for q in points if q.panel == panel):
            for m, c in p.cells.items():
                slot = variants.index(p.variant) * len(modes) + modes.index(m)
                x = p.rate_hz / 1e3 + (slot - (n_slots - 1) / 2) * step
                if c.n_ok:
                    ax.errorbar([x], [c.mean], yerr=[c.se if np.isfinite(c.se) else 0.0], color=colors[m],
                                marker=markers[p.variant], ms=5, capsize=2, lw=1, linestyle="none")
                    finite.append(c.mean)
                if c.n_diverged:
                    any_div = True
                    if c.n_ok:
                        ax.plot([x], [c.mean], marker="x", color="red", ms=10, mew=2, linestyle="none")
                    else:
                        ax.plot([x], [0.96], marker="x", color="red", ms=10, mew=2, linestyle="none",
                                transform=tr, clip_on=False)
                    ax.annotate(str(c.n_diverged), (x, 0.96) if not c.n_ok else (x, c.mean),
                                xycoords=tr if not c.n_ok else "data", textcoords="offset points",
                                xytext=(5, 3), color="red", fontsize=7)
        pos = [f for f in finite if f > 0]
        if pos:
            ax.set_yscale("log")
        ax.axhline(rrec.RHO_STAR_REQUIREMENT, color="k", ls="--", lw=0.8)
        ax.set_xticks(rates)
        ax.set_xticklabels([f"{r:g}" for r in rates])
        if rates:
            ax.set_xlim(rates[0] - 0.6 * spacing, rates[-1] + 0.6 * spacing)
        ax.set_xlabel("loop rate [kHz]")
        ax.set_title(panel if panel == NO_ATMOSPHERE else f"condition {panel}", fontsize=10)
        if not finite:
            ax.text(0.5, 0.5, "no ok run", transform=ax.transAxes, ha="center", va="center", color="0.4")
    axes[0][0].set_ylabel("rho_star, outer fibers [fraction of the star]")
    handles = [Line2D([], [], color=colors[m], marker="o", linestyle="none", label=LWE_LABEL.get(m, m))
               for m in modes]
    handles += [Line2D([], [], color="0.3", marker=markers[v], linestyle="none", label=v) for v in variants]
    handles.append(Line2D([], [], color="k", ls="--", lw=0.8, label="requirement 1e-4"))
    if any_div:
        handles.append(Line2D([], [], color="red", marker="x", mew=2, linestyle="none",
                              label="diverged runs (count; at the top: none ok)"))
    fig.legend(handles=handles, fontsize=7, loc="outside right center")
    fig.suptitle("rho_star with and without the low-wind effect (mean ± SE over seeds)", fontsize=11)
    return fig


def lwe_report(ds: Any, out_dir: Any, store_path: str = "", dpi: int = 110) -> Path:
    """Write ``lwe.png`` (:func:`lwe_figure`) and ``lwe.md`` (:func:`lwe_table`) into ``out_dir``."""
    import matplotlib  # local: selects the Agg backend, and only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: selects the Agg backend, and only when a figure is drawn

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig = lwe_figure(ds)
    fig.savefig(out / "lwe.png", dpi=dpi)
    plt.close(fig)
    counts: Dict[str, int] = {}
    for s in statuses(ds):
        counts[str(s) or "not done"] = counts.get(str(s) or "not done", 0) + 1
    seeds = sorted({int(s) for s in np.asarray(ds["seed"].values).tolist()}) if "seed" in ds.coords else []
    text = [f"# Low-wind effect: {Path(store_path).name or 'store'}", "",
            f"{ds.sizes['run']} runs ({', '.join(f'{v} {k}' for k, v in sorted(counts.items()))}); seeds {seeds}.",
            "", "![rho_star with and without the LWE](lwe.png)", "",
            "One panel per condition (`no atmosphere`: `atmosphere.enabled=false`, the LWE alone); colours: "
            "LWE mode; markers: B-WFS; red crosses: points with diverged runs.", "",
            lwe_table(ds), ""]
    (out / "lwe.md").write_text("\n".join(text))
    return out


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m ristretto_grid.analysis.lwe STORE [OUT]`` (``pipelines/lwe_report``): 0 done, 2 bad input."""
    ap = argparse.ArgumentParser(prog="lwe_report", description="rho_star with and without the low-wind "
                                 "effect of a results store: OUT/lwe.png and OUT/lwe.md")
    ap.add_argument("store")
    ap.add_argument("out", nargs="?", help="output folder (default: <store>-lwe next to the store)")
    a = ap.parse_args(argv)
    store = Path(a.store)
    try:
        ds = open_store(store)
    except FileNotFoundError as exc:
        print(f"lwe_report: {exc}", file=sys.stderr)
        return 2
    out = Path(a.out) if a.out else store.with_name(store.name.removesuffix(".zarr") + "-lwe")

    if is_sensors(ds):                    # the B-WFS types (conf/grid/lwe_sensors.yaml)
        sensor_report(ds, out, store_path=str(store))
        print(f"lwe_report: wrote {out / 'lwe_sensors.png'} and {out / 'lwe_sensors.md'}")
        return 0
    if is_scan(ds):                       # the amplitude scan (conf/grid/lwe_scan*.yaml)
        scan_report(ds, out, store_path=str(store))
        print(f"lwe_report: wrote {out / 'lwe_scan.png'} and {out / 'lwe_scan.md'}")
        return 0
    lwe_report(ds, out, store_path=str(store))
    print(f"lwe_report: wrote {out / 'lwe.png'} and {out / 'lwe.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
