"""The B-WFS types under the low-wind effect and strong turbulence (conf/grid/lwe_sensors.yaml).

A run's **sensor** is ``xao.bwfs.type`` with its ``xao.bwfs.phase_shift_rad`` (``Zernike π/8``,
``pyramid``), its **gate** ``xao.bwfs.min_optical_gain`` (the B-WFS hand-over gate; 0 = off), its
point the condition, airmass and LWE step RMS (``lwe.amplitude_m``). A key that is not a run
coordinate is read from the runs' stored configs, else its schema default.

A diverged run is counted **before the hand-over** when it ended (``t_end_s``) before
``xao.t_switch_s``: the R-WFS lost it alone and the B-WFS type played no part. The divergences
after the hand-over are the B-WFS's. An ok run whose ``t_bwfs_switch_s`` is NaN never handed over
(the gate refused the B-WFS for the whole run).

``sensor_tables(ds)``: Markdown tables (divergences per sensor and gate; per point; rho_star of the
ok runs, mean ± standard error over the seeds). ``sensor_figure(ds)``: rho_star against the
condition, one panel per (step RMS, airmass), one colour per sensor, solid gate on and dashed gate
off, with the number of diverged runs per point below. ``sensor_report(ds, out)`` writes
``lwe_sensors.png`` and ``lwe_sensors.md``; ``pipelines/lwe_report`` calls it for a store with an
``xao.bwfs.type`` and an ``lwe.amplitude_m`` axis.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional

import numpy as np

from ..grid.expand import coord_name
from .figures import _colors
from .lwe_scan import AMPLITUDE_KEY, bwfs_type_label, config_values, gate_label, write_report
from .tables import mean_se, outer_mean, statuses

TYPE_KEY = "xao.bwfs.type"
_KEYS = {"type": (TYPE_KEY, "zernike"), "shift": ("xao.bwfs.phase_shift_rad", math.pi / 8),
         "condition": ("condition.name", "p50"), "airmass": ("airmass", 1.0),
         "amplitude": (AMPLITUDE_KEY, math.nan), "gate": ("xao.bwfs.min_optical_gain", 0.3),
         "t_switch": ("xao.t_switch_s", 0.1)}
_CONDITION_ORDER = ("p10", "p25", "p50", "p75", "p90", "lowwind")


def is_sensors(ds: Any) -> bool:
    """A store of the B-WFS comparison: ``xao.bwfs.type`` and ``lwe.amplitude_m`` are run coordinates."""
    return coord_name(TYPE_KEY) in ds.coords and coord_name(AMPLITUDE_KEY) in ds.coords


def _runs(ds: Any) -> Dict[str, List[Any]]:
    v = config_values(ds, _KEYS, missing=("", "null"))
    n = ds.sizes["run"]
    v["sensor"] = [bwfs_type_label(str(t), float(s)) for t, s in zip(v["type"], v["shift"])]
    v["gate"] = [float(g) for g in v["gate"]]
    v["status"] = [str(s) for s in statuses(ds)]
    t_end = np.asarray(ds["t_end_s"].values, float) if "t_end_s" in ds else np.full(n, np.nan)
    t_sw = np.asarray(ds["t_bwfs_switch_s"].values, float) if "t_bwfs_switch_s" in ds else np.full(n, np.nan)
    v["before"] = [s == "diverged" and np.isfinite(te) and te < float(ts)
                   for s, te, ts in zip(v["status"], t_end, v["t_switch"])]
    v["no_handover"] = [s == "ok" and not np.isfinite(t) for s, t in zip(v["status"], t_sw)]
    v["relocks"] = np.asarray(ds["n_relocks"].values, float).tolist() if "n_relocks" in ds else [math.nan] * n
    v["rho"] = np.asarray(outer_mean(ds, "rho_star").values, float).tolist()
    return v


def _sensors(v: Dict[str, List[Any]]) -> List[str]:
    """The sensor labels: the Zernikes by increasing phase shift, then the others."""
    order = {"zernike": 0}
    keys = {lab: (order.get(str(t), 1), float(s) if t == "zernike" else 0.0, lab)
            for t, s, lab in zip(v["type"], v["shift"], v["sensor"])}
    return sorted(keys, key=keys.get)


def _conditions(v: Dict[str, List[Any]]) -> List[str]:
    cs = set(v["condition"])
    return [c for c in _CONDITION_ORDER if c in cs] + sorted(cs - set(_CONDITION_ORDER))


def _idx(v: Dict[str, List[Any]], **sel: Any) -> List[int]:
    n = len(v["status"])
    return [i for i in range(n) if all(v[k][i] == val for k, val in sel.items())]


def _gates(v: Dict[str, List[Any]]) -> List[float]:
    return sorted(set(v["gate"]), reverse=True)


def divergence_summary(ds: Any, runs: Optional[Dict[str, List[Any]]] = None) -> str:
    """Per sensor and gate: runs, ok, diverged (before / after the hand-over), no hand-over, relocks.
    ``runs``: the per-run values of ``ds`` when already read (:func:`_runs`)."""
    v = _runs(ds) if runs is None else runs
    rows = ["| B-WFS | gate | runs | ok | diverged | before the hand-over (R-WFS) | after the hand-over (B-WFS) | "
            "ok, never handed over | R-WFS re-acquisitions per ok run |",
            "|---|---|---|---|---|---|---|---|---|"]
    for s in _sensors(v):
        for g in _gates(v):
            idx = _idx(v, sensor=s, gate=g)
            if not idx:
                continue
            st = [v["status"][i] for i in idx]
            div = [i for i in idx if v["status"][i] == "diverged"]
            before = sum(1 for i in div if v["before"][i])
            rel = mean_se([v["relocks"][i] for i in idx if v["status"][i] == "ok"])
            rel_s = f"{rel[0]:.2f} ± {rel[1]:.2f}" if np.isfinite(rel[1]) else (f"{rel[0]:.2f}" if np.isfinite(rel[0]) else "—")
            rows.append(f"| {s} | {gate_label(g)} | {len(idx)} | {st.count('ok')} | {len(div)} | {before} | "
                        f"{len(div) - before} | {sum(1 for i in idx if v['no_handover'][i])} | {rel_s} |")
    return "\n".join(rows)


def _point_table(v: Dict[str, List[Any]], cell: Callable[[Dict[str, List[Any]], List[int]], str],
                 skip_empty: bool) -> str:
    """Markdown table, one row per sensor, gate, step RMS and airmass, one column per condition;
    ``cell(v, run indices)`` writes a cell (rows of empty cells are left out when ``skip_empty``)."""
    conds = _conditions(v)
    rows = ["| B-WFS | gate | step [um RMS] | airmass | " + " | ".join(conds) + " |",
            "|---|---|---|---|" + "---|" * len(conds)]
    for s in _sensors(v):
        for g in _gates(v):
            for a in sorted(set(v["amplitude"])):
                for am in sorted(set(v["airmass"])):
                    cells = [cell(v, _idx(v, sensor=s, gate=g, amplitude=a, airmass=am, condition=c)) for c in conds]
                    if any(cells) or not skip_empty:
                        rows.append(f"| {s} | {gate_label(g)} | {float(a) * 1e6:g} | {float(am):g} | "
                                    + " | ".join(cells) + " |")
    return "\n".join(rows)


def _divergence_cell(v: Dict[str, List[Any]], idx: List[int]) -> str:
    if not idx:
        return ""
    after = sum(1 for i in idx if v["status"][i] == "diverged" and not v["before"][i])
    before = sum(1 for i in idx if v["before"][i])
    return f"{after} / {len(idx)}" + (f" (+{before})" if before else "")


def _rho_cell(v: Dict[str, List[Any]], idx: List[int]) -> str:
    m, se, k = mean_se([v["rho"][i] for i in idx if v["status"][i] == "ok"])
    if not np.isfinite(m):
        return "—"
    return f"{m:.2e} ± {se:.1e} ({k})" if np.isfinite(se) else f"{m:.2e} ({k})"


def divergence_points(ds: Any, runs: Optional[Dict[str, List[Any]]] = None) -> str:
    """Diverged after the hand-over / runs, per sensor, gate, step RMS and airmass (rows) and condition."""
    return _point_table(_runs(ds) if runs is None else runs, _divergence_cell, skip_empty=True)


def rho_points(ds: Any, runs: Optional[Dict[str, List[Any]]] = None) -> str:
    """rho_star of the ok runs (mean ± SE over the seeds, n ok), per sensor, gate, step, airmass, condition."""
    return _point_table(_runs(ds) if runs is None else runs, _rho_cell, skip_empty=False)


def sensor_figure(ds: Any):
    """The figure of the module docstring."""
    import matplotlib.pyplot as plt  # local: only when a figure is drawn

    v = _runs(ds)
    sensors, conds = _sensors(v), _conditions(v)
    panels = [(a, am) for a in sorted(set(v["amplitude"])) for am in sorted(set(v["airmass"]))]
    colors = dict(zip(sensors, _colors(len(sensors))))
    x = np.arange(len(conds))
    fig, axes = plt.subplots(2, len(panels), figsize=(3.6 * len(panels), 6.2), squeeze=False, sharex=True,
                             sharey="row", layout="constrained", gridspec_kw={"height_ratios": [2.2, 1]})
    for j, (a, am) in enumerate(panels):
        top, bot = axes[0, j], axes[1, j]
        for k, s in enumerate(sensors):
            for g, style in zip(_gates(v), ("-o", "--s", ":^", "-.v")):
                m, se, nd = [], [], []
                for c in conds:
                    idx = _idx(v, sensor=s, gate=g, amplitude=a, airmass=am, condition=c)
                    ms = mean_se([v["rho"][i] for i in idx if v["status"][i] == "ok"])
                    m.append(ms[0])
                    se.append(ms[1] if np.isfinite(ms[1]) else 0.0)
                    done = [i for i in idx if v["status"][i]]
                    nd.append(sum(1 for i in done if v["status"][i] == "diverged") if done else math.nan)
                top.errorbar(x, m, yerr=se, fmt=style, color=colors[s], ms=3, capsize=2,
                             label=f"{s}, {gate_label(g)}" if j == 0 else None, alpha=1.0 if g > 0 else 0.7)
                off = (k - (len(sensors) - 1) / 2) * 0.09 + (0.0 if g > 0 else 0.04)
                bot.plot(x + off, nd, style, color=colors[s], ms=4, mfc=colors[s] if g > 0 else "none", alpha=1.0 if g > 0 else 0.7)
        top.set_yscale("log")
        top.set_title(f"step {float(a) * 1e6:g} um RMS, airmass {float(am):g}", fontsize=9)
        top.grid(True, which="both", alpha=0.3)
        bot.set_xticks(x, conds)
        bot.set_xlabel("condition")
        bot.grid(True, alpha=0.3)
    axes[0, 0].set_ylabel("rho_star of the ok runs")
    axes[1, 0].set_ylabel("diverged runs")
    fig.legend(loc="outside lower center", ncol=4, fontsize=7)
    fig.suptitle("B-WFS types under a petal-piston LWE and turbulence (mean ± SE over the ok seeds; "
                 "filled: gate on, open: gate off)", fontsize=10)
    return fig


def sensor_tables(ds: Any) -> str:
    """The three Markdown tables of :func:`sensor_report`, with their headings."""
    v = _runs(ds)                         # the stored configs are parsed once for the three tables
    return "\n".join(["## Divergences per B-WFS type and hand-over gate", "", divergence_summary(ds, v), "",
                      "## Diverged after the hand-over / runs, per point (+N: diverged before it)", "",
                      divergence_points(ds, v), "",
                      "## rho_star of the ok runs (mean ± SE over the seeds; in brackets: ok runs)", "",
                      rho_points(ds, v), ""])


def sensor_report(ds: Any, out_dir: Any, store_path: str = "", dpi: int = 110) -> Path:
    """Write ``lwe_sensors.png`` and ``lwe_sensors.md`` into ``out_dir``."""
    return write_report(ds, out_dir, "lwe_sensors", sensor_figure,
                        f"B-WFS types under the LWE: {Path(store_path).name or 'store'}", "B-WFS types",
                        ["A divergence before the hand-over (`t_end_s` < `xao.t_switch_s`) is the R-WFS's alone; "
                         "after it, the B-WFS's. `never handed over`: the gate kept the B-WFS out for the whole run.",
                         "", sensor_tables(ds)], dpi=dpi)
