"""The control laws side by side: a store of ``conf/grid/controllers.yaml``.

The grid: condition (p10 / p50 / p90) x ``xao.rate_hz`` x (``xao.delay_frames``, ``xao.gain``)
x ``xao.gain_mode`` (fixed | optimized) x ``xao.controller`` (integrator | predictive) at
airmass 1.25, usually with several seeds (``seed=1,2,3``). Store coordinates along ``run``
(grid/expand.py ``coord_name``): ``condition``, ``rate_hz``, ``delay_frames``, ``gain``,
``xao_gain_mode``, ``xao_controller``, ``seed`` (and ``airmass``).

Numbers per grid point (a seed ensemble), from :func:`ristretto_grid.analysis.tables.runs_frame`:

* ``rho_star``: the star's coupling averaged over the 6 outer fibers and the science
  wavelengths [fraction]; ``t_rel``: the record's ``relative_integration_time``
  (rho_star / 1e-4) (0.5 / rho_planet)^2 [1];
* the mean over the seeds whose run is ``ok`` and its standard error, the sample standard
  deviation (``ddof=1``) / sqrt(n) (NaN for n = 1: no error bar); a point with no ok run has
  NaN numbers, drawn as an ``x`` at the bottom of its panel; the statuses of all its runs are
  counted in the table.

:func:`controllers_summary` (a DataFrame), :func:`controllers_figure` (rho_star above, t_rel
below, one column per condition, x = the 4 loop settings, one marker per law with its error
bar, the rho_star = 1e-4 requirement and t_rel = 1 lines), :func:`controllers_table` (Markdown)
and :func:`make_controllers_report` (``controllers.png`` + ``controllers.md``), also
``python -m ristretto_grid.analysis.controllers STORE [OUT_DIR]`` (``pipelines/controllers_report``).
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple
import argparse

import numpy as np
import xarray as xr
import pandas as pd
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from .tables import mean_se, runs_frame  # noqa: F401 - (mean, SE, n) of the ok seeds, also used by the tests

from .. import record as rrec
from ..grid.store import open_store

LOOP_KEYS = ("rate_hz", "delay_frames", "gain")           # the 4 loop settings (x axis)
LAW_KEYS = ("xao_gain_mode", "xao_controller")            # the control law (markers)
PANEL_KEYS = ("condition", "airmass")                     # one panel per condition (and airmass if several)
#: the laws in drawing order: (gain_mode, controller)
LAWS = (("fixed", "integrator"), ("optimized", "integrator"), ("fixed", "predictive"), ("optimized", "predictive"))
_MARKERS = {"integrator": "o", "predictive": "s"}


def _open(store: Any) -> xr.Dataset:
    if isinstance(store, xr.Dataset):
        return store

    return open_store(store)


def controllers_summary(ds: xr.Dataset):
    """One row per grid point (panel keys, loop settings, law), sorted: ``n_runs``, ``n_ok``,
    ``statuses`` (e.g. ``"ok 2, diverged 1"``), ``rho_star_mean`` / ``rho_star_se``,
    ``t_rel_mean`` / ``t_rel_se`` (over the ok seeds; module docstring). Raises ``KeyError``
    naming the missing coordinates when the store is not a controllers grid."""
    frame = runs_frame(ds)
    need = ("condition",) + LOOP_KEYS + LAW_KEYS
    missing = [k for k in need if k not in frame.columns]
    if missing:
        raise KeyError(f"not a controllers store (conf/grid/controllers.yaml): no coordinate {missing}")
    panel = [k for k in PANEL_KEYS if k in frame.columns]
    keys = panel + list(LOOP_KEYS) + list(LAW_KEYS)
    rows: List[Dict[str, Any]] = []
    for key, g in frame.groupby(keys, sort=False, dropna=False):
        rm, rse, n_ok = mean_se(g["rho_star"].to_numpy())
        tm, tse, _ = mean_se(g["t_rel"].to_numpy())
        counts: Dict[str, int] = {}
        for s in g["status"]:
            s = str(s) or "not run"
            counts[s] = counts.get(s, 0) + 1
        order = sorted(counts, key=lambda s: (s != rrec.STATUS_OK, s))
        rows.append({**dict(zip(keys, key)), "n_runs": len(g), "n_ok": int((g["status"] == rrec.STATUS_OK).sum()),
                     "statuses": ", ".join(f"{s} {counts[s]}" for s in order),
                     "rho_star_mean": rm, "rho_star_se": rse, "t_rel_mean": tm, "t_rel_se": tse})
    out = pd.DataFrame(rows)
    cond_order = _condition_order(frame)
    out["_c"] = out["condition"].map(cond_order)
    law_rank = {law: i for i, law in enumerate(LAWS)}
    out["_l"] = [law_rank.get((str(a), str(b)), len(LAWS)) for a, b in zip(out["xao_gain_mode"], out["xao_controller"])]
    sort = ["_c"] + [k for k in panel if k != "condition"] + list(LOOP_KEYS) + ["_l"]
    return out.sort_values(sort, kind="stable").drop(columns=["_c", "_l"]).reset_index(drop=True)


def _condition_order(frame) -> Dict[str, int]:
    """Conditions from good to bad seeing (by ``seeing_arcsec`` when the store has it)."""
    conds = list(dict.fromkeys(str(c) for c in frame["condition"]))
    if "seeing_arcsec" in frame.columns:
        see = {str(c): float(s) for c, s in zip(frame["condition"], frame["seeing_arcsec"])}
        conds.sort(key=lambda c: (see.get(c, math.inf), c))
    else:
        conds.sort()
    return {c: i for i, c in enumerate(conds)}


def loop_label(rate_hz: float, delay_frames: int, gain: float) -> str:
    """x tick label of a loop setting: ``2 kHz / d=1, g=1``."""
    return f"{float(rate_hz) / 1e3:g} kHz\nd={int(delay_frames)}, g={float(gain):g}"


def _panels(summary) -> Tuple[List[Tuple[Tuple[Any, ...], Any]], List[str]]:
    panel = [k for k in PANEL_KEYS if k in summary.columns]
    if "airmass" in panel and summary["airmass"].nunique() <= 1:
        panel.remove("airmass")
    return [(k if isinstance(k, tuple) else (k,), g) for k, g in summary.groupby(panel, sort=False)], panel


def controllers_figure(ds: xr.Dataset, summary: Any = None) -> Any:
    """rho_star (top row, log, the 1e-4 requirement line) and t_rel (bottom row, log, the
    t_rel = 1 line) against the 4 loop settings, one column per condition, one marker per
    (gain_mode, controller) with its standard-error bar (module docstring). Returns a
    :class:`matplotlib.figure.Figure` (no pyplot)."""
    s = controllers_summary(ds) if summary is None else summary
    panels, panel_keys = _panels(s)
    settings = sorted({tuple(r) for r in s[list(LOOP_KEYS)].itertuples(index=False)},
                      key=lambda t: (float(t[0]), int(t[1]), float(t[2])))
    xpos = {t: i for i, t in enumerate(settings)}
    laws = [law for law in LAWS if ((s["xao_gain_mode"] == law[0]) & (s["xao_controller"] == law[1])).any()]
    laws += sorted({(str(a), str(b)) for a, b in zip(s["xao_gain_mode"], s["xao_controller"])} - set(laws))

    colors = {law: colormaps["tab10"](i) for i, law in enumerate(laws)}
    width = 0.8 / max(len(laws), 1)
    ncol = len(panels)
    fig = Figure(figsize=(max(6.0, 4.2 * ncol), 7.4), layout="constrained")
    axes = np.asarray(fig.subplots(2, ncol, squeeze=False, sharex=True, sharey="row"))
    row_values: List[List[float]] = [[], []]
    rows = (("rho_star", r"$\rho_\star$ (outer fibers, science band)", rrec.RHO_STAR_REQUIREMENT,
             r"requirement $\rho_\star = 10^{-4}$"),
            ("t_rel", r"$t_\mathrm{rel}$ (relative integration time)", 1.0, r"$t_\mathrm{rel} = 1$"))
    gaps = False
    for j, (pkey, g) in enumerate(panels):
        title = ", ".join(f"{k} {v}" if k != "condition" else str(v) for k, v in zip(panel_keys, pkey))
        for i, (var, ylabel, line, line_label) in enumerate(rows):
            ax = axes[i, j]
            finite = []
            for li, law in enumerate(laws):
                sel = g[(g["xao_gain_mode"] == law[0]) & (g["xao_controller"] == law[1])]
                if sel.empty:
                    continue
                x = np.array([xpos[tuple(r)] for r in sel[list(LOOP_KEYS)].itertuples(index=False)], float)
                x = x - 0.4 + width * (li + 0.5)
                m = sel[f"{var}_mean"].to_numpy(float)
                se = sel[f"{var}_se"].to_numpy(float)
                ok = np.isfinite(m)
                finite.extend(m[ok])
                err = np.where(np.isfinite(se), se, 0.0)
                ax.errorbar(x[ok], m[ok], yerr=err[ok], fmt=_MARKERS.get(law[1], "o"), color=colors[law],
                            mfc=colors[law] if law[0] == "optimized" else "white", ms=6, capsize=3, lw=1.2,
                            label=f"{law[1]}, {law[0]} gains" if j == 0 and i == 0 else None)
                if (~ok).any():
                    gaps = True
                    ax.plot(x[~ok], np.zeros((~ok).sum()), linestyle="none", marker="x", color=colors[law],
                            mew=2, transform=ax.get_xaxis_transform(), clip_on=False)
            ax.axhline(line, color="0.25", ls="--", lw=1, label=line_label if j == 0 else None)
            ax.set_yscale("log")
            row_values[i].extend(v for v in finite if v > 0)
            ax.set_xticks(range(len(settings)), [loop_label(*t) for t in settings], fontsize=8)
            ax.set_xlim(-0.6, len(settings) - 0.4)
            ax.grid(True, axis="y", which="major", alpha=0.3)
            if j == 0:
                ax.set_ylabel(ylabel)
            else:
                ax.tick_params(labelleft=True)
            if i == 0:
                ax.set_title(title)
    for i, (_, _, line, _) in enumerate(rows):      # one y range per row (shared): the panels compare
        v = row_values[i] + [line]
        axes[i, 0].set_ylim(min(v) / 2.0, max(v) * 2.0)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    h2, l2 = axes[1, 0].get_legend_handles_labels()
    handles, labels = handles + h2[-1:], labels + l2[-1:]
    if gaps:
        handles.append(Line2D([], [], color="0.3", marker="x", linestyle="none", mew=2))
        labels.append("no ok run (diverged / failed)")
    fig.legend(handles, labels, loc="outside lower center", ncol=min(4, len(handles)), fontsize=8)
    n = int(s["n_runs"].max()) if len(s) else 0
    fig.suptitle(f"Control laws side by side: mean over the seeds ({n} per point) with standard errors", fontsize=10)
    return fig


def _pm(m: float, se: float) -> str:
    if not math.isfinite(m):
        return "-"
    if not math.isfinite(se):
        return f"{m:.3e}"
    return f"{m:.3e} ± {se:.1e}"


def controllers_table(ds: xr.Dataset, summary: Any = None) -> str:
    """Markdown table of :func:`controllers_summary`: one row per grid point, rho_star and
    t_rel as ``mean ± SE`` (``%.3e ± %.1e``; the mean alone for one ok seed, ``-`` for none),
    the ok seeds out of the runs and the statuses."""
    s = controllers_summary(ds) if summary is None else summary
    panel = [k for k in PANEL_KEYS if k in s.columns and (k == "condition" or s[k].nunique() > 1)]
    head = panel + ["rate [Hz]", "delay [frames]", "gain", "gain mode", "controller", "n ok / runs",
                    "rho_star (mean ± SE)", "t_rel (mean ± SE)", "statuses"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in s.itertuples(index=False):
        d = r._asdict()
        cells = [str(d[k]) for k in panel] + [f"{float(d['rate_hz']):g}", str(int(d["delay_frames"])),
                                              f"{float(d['gain']):g}", str(d["xao_gain_mode"]),
                                              str(d["xao_controller"]), f"{d['n_ok']} / {d['n_runs']}",
                                              _pm(d["rho_star_mean"], d["rho_star_se"]),
                                              _pm(d["t_rel_mean"], d["t_rel_se"]), str(d["statuses"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def make_controllers_report(store: Any, out_dir: Any) -> Dict[str, Path]:
    """Write ``controllers.png`` (the figure) and ``controllers.md`` (the table, with the
    figure) for a controllers store (a path or an open Dataset) into ``out_dir``; returns
    ``{"figure": path, "markdown": path}``."""
    ds = _open(store)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        s = controllers_summary(ds)
        fig = controllers_figure(ds, s)
    png = out / "controllers.png"
    fig.savefig(png, dpi=120)
    name = ds.attrs.get("title", "") or (str(store) if not isinstance(store, xr.Dataset) else "")
    n_ok, n = int(s["n_ok"].sum()), int(s["n_runs"].sum())
    md = out / "controllers.md"
    md.write_text(
        "# Control laws side by side\n\n"
        f"Store: {name}. {len(s)} grid points, {n} runs, {n_ok} ok. Mean over the ok seeds with its "
        "standard error (sample standard deviation, ddof = 1, / sqrt(n)); rho_star: the outer "
        "fibers and the science wavelengths; t_rel: the relative integration time "
        "(rho_star / 1e-4)(0.5 / rho_planet)^2 (<= 1 meets the requirement).\n\n"
        "![controllers](controllers.png)\n\n" + controllers_table(ds, s))
    return {"figure": png, "markdown": md}


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m ristretto_grid.analysis.controllers",
                                description="controllers.png + controllers.md of a controllers-grid store")
    p.add_argument("store", help="results store (conf/grid/controllers.yaml)")
    p.add_argument("out_dir", nargs="?", help="output folder (default: <store>-controllers)")
    a = p.parse_args(argv)
    store = Path(a.store)
    if not store.exists():
        print(f"no store at {store}")
        return 2
    out = Path(a.out_dir) if a.out_dir else store.with_name(store.name.removesuffix(".zarr") + "-controllers")
    try:
        paths = make_controllers_report(store, out)
    except KeyError as exc:
        print(exc.args[0] if exc.args else exc)
        return 2
    print(f"wrote {paths['figure']} and {paths['markdown']}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
