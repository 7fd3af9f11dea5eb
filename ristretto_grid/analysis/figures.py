"""Figures of a results store: the figures of merit against the sweep axes.

Every function takes a store opened with :func:`ristretto_grid.grid.store.open_store`
(dimension ``run``) and returns a :class:`matplotlib.figure.Figure` built without pyplot
(no global figure registry, works under the Agg backend and displays in a notebook).
:func:`make_figures` writes them all as PNG (``ristretto-grid plot``).

Conventions: couplings are fractions [1] of the star's (planet's) light; "rho_star" in a
figure means the mean over the 6 outer fibers and the science wavelengths unless the figure
is per fiber / per wavelength; the seeing is the zenith seeing at 500 nm [arcsec]; the PSF
is normalised to the peak of the unaberrated PSF, its axes in lambda/D at 730 nm.  A grid
point (the runs that differ only by their seed, :func:`ristretto_grid.analysis.tables.points_frame`)
is the mean over its ok seeds; where a point has several, every figure shows the standard
error of that mean (sample standard deviation / sqrt(n)): error bars on the points and lines,
``mean±se`` in the cells of the integration-time map; the per-run figures (couplings, PSF)
show the chosen run's point averaged over its ok seeds.  A store of one seed per point draws
no error bar.  A point with no ok run is a gap, marked with an ``x`` at the bottom of the panel.  Axes
switch to a log scale when the data span more than a decade.  A store without some axis
(one airmass, one rate) gives fewer panels / lines, never an error.
"""
from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple
import textwrap

import numpy as np
import xarray as xr
import pandas as pd
from matplotlib import colormaps
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Rectangle
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

from .. import record as rrec
from .tables import (LAMBDA_PSF_M, describe_key, line_keys, mean_se, outer_fibers, outer_mean, point_indices,
                     point_of, run_coord_names, runs_frame, select_run, str_values)
from ..grid.store import load_config_yaml
from .compare import _mean_se

X_SEEING = "seeing_arcsec"
PANEL = "airmass"


class FigureSkipped(Exception):
    """The store has nothing for this figure (the message says why)."""


# --------------------------------------------------------------------------- helpers
def _figure(n_panels: int, width: float = 4.6, height: float = 3.8, ncols: Optional[int] = None):
    ncols = ncols or n_panels
    nrows = int(math.ceil(n_panels / ncols))
    fig = Figure(figsize=(max(5.0, width * ncols), height * nrows + 0.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False).ravel())
    for ax in axes[n_panels:]:
        ax.set_visible(False)
    return fig, list(axes[:n_panels])


def _spans_decades(values: Any, factor: float = 10.0) -> bool:
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v) & (v > 0)]
    return v.size >= 2 and v.max() / v.min() > factor


def _auto_log(ax: Any, values: Any, axis: str = "y") -> None:
    if _spans_decades(values):
        (ax.set_yscale if axis == "y" else ax.set_xscale)("log")
        _log_ticks(ax, axis)


def _log_ticks(ax: Any, axis: str = "y") -> None:
    """Readable ticks on a log axis: labels at 1, 2, 5 x 10^k when the axis spans less than
    three decades, at the decades otherwise; no labels on the other minor ticks (matplotlib
    labels them on a short log axis, and they overlapped)."""
    a = ax.yaxis if axis == "y" else ax.xaxis
    lo, hi = (ax.get_ylim() if axis == "y" else ax.get_xlim())
    span = math.log10(hi / lo) if lo > 0 and hi > lo else 3.0
    subs = (1.0, 2.0, 5.0) if span < 3 else (1.0,)
    a.set_major_locator(LogLocator(base=10.0, subs=subs))
    a.set_minor_locator(LogLocator(base=10.0, subs=tuple(float(k) for k in range(2, 10) if k not in subs)))
    a.set_major_formatter(FuncFormatter(_log_label))
    a.set_minor_formatter(NullFormatter())


def _log_label(v: float, _pos: Any = None) -> str:
    if v <= 0:
        return ""
    if 1e-2 <= v < 1e3:
        return f"{v:g}"
    m, e = f"{v:.0e}".split("e")
    return f"{m}e{int(e)}"


def _nanmean_se(v: np.ndarray) -> Tuple[float, float]:
    """Mean and standard error of the finite values (error bar 0 for a single value)."""
    m, se = _mean_se(v)
    return m, (0.0 if math.isinf(se) else se)


def _seed_mean(values: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, standard error and count of the finite values along axis 0 (the seeds of a
    point): the standard error NaN where fewer than 2 values (:func:`tables.mean_se`)."""
    v = np.asarray(values, dtype=float)
    flat = v.reshape(v.shape[0], -1) if v.ndim > 1 else v.reshape(-1, 1)
    res = [mean_se(flat[:, j]) for j in range(flat.shape[1])]
    shape = v.shape[1:]
    m = np.array([r[0] for r in res]).reshape(shape)
    se = np.array([r[1] for r in res]).reshape(shape)
    n = np.array([r[2] for r in res]).reshape(shape)
    return m, se, n


def _has_se(se: Any) -> bool:
    """True when some standard error is finite (a point with >= 2 ok seeds)."""
    a = np.asarray(se, dtype=float)
    return bool(np.isfinite(a).any())


def _no_data(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=9, color="0.3",
            wrap=True)


def _wl_range_nm(ds: xr.Dataset) -> str:
    wl = np.asarray(ds["wavelength"].values, dtype=float) * 1e9
    return f"{wl.min():.0f}-{wl.max():.0f} nm" if wl.size > 1 else f"{wl[0]:.0f} nm"


def _groups(frame, keys: Sequence[str]) -> List[Tuple[Tuple[Any, ...], Any]]:
    if not keys:
        return [((), frame)]
    return [((k,) if not isinstance(k, tuple) else k, g) for k, g in frame.groupby(list(keys), sort=True)]


def _run_label(ds: xr.Dataset, run: str, seeds: str = "") -> str:
    """The run's label and id; with ``seeds`` (a seed mean) its ``seed=`` item is dropped."""
    i = str_values(ds["run"].values).index(run)
    lab = str_values(ds["label"].values)[i] if "label" in ds else ""
    if seeds:
        lab = " ".join(w for w in lab.split() if not w.startswith("seed="))
    return f"{lab} [{run[:8]}]" if lab else run


def _run_title(prefix: str, ds: xr.Dataset, run: str, seeds: str = "") -> str:
    """Title of a per-run figure, wrapped at 110 characters; ``seeds`` on a line of its own."""
    text = "\n".join(textwrap.wrap(f"{prefix}: {_run_label(ds, run, seeds)}", 110))
    return text + (f"\n({seeds})" if seeds else "")


def _condition_ticks(ax: Any, frame, x: str) -> None:
    """Name the conditions (p10 ...) on the top axis when they go with the seeing."""
    if "condition" not in frame or x != X_SEEING:
        return
    pairs = frame[[x, "condition"]].drop_duplicates()
    if pairs[x].nunique() != len(pairs):
        return
    top = ax.secondary_xaxis("top")
    top.set_xticks(pairs[x].to_numpy(dtype=float), [str(c) for c in pairs["condition"]], fontsize=7)


# --------------------------------------------------------------------------- the figures
#: Line styles of :func:`rho_star_vs_seeing`'s ``linestyle_by`` values, in order.
LINESTYLES = ("-", "--", ":", "-.")
_FULL_LIKE = ("true", "full", "on", "yes", "enabled", "baseline")


def style_order(values: Sequence[Any]) -> List[Any]:
    """The distinct ``values`` in line-style order: the "full" ones first (``True`` and the
    texts true / full / on / yes / enabled / baseline, any case), then the rest sorted
    (``False`` after ``True``, numbers ascending, texts alphabetical)."""
    def full(v: Any) -> bool:
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        return isinstance(v, str) and v.strip().lower() in _FULL_LIKE

    def key(v: Any) -> Tuple[int, int, Any]:
        if isinstance(v, (bool, np.bool_)):
            return (0 if v else 1, 0, 0)
        if isinstance(v, (int, float, np.integer, np.floating)):
            return (0 if full(v) else 1, 1, float(v))
        return (0 if full(v) else 1, 2, str(v))

    out: List[Any] = []
    for v in values:
        v = v.item() if isinstance(v, np.generic) else v
        if v not in out:
            out.append(v)
    return sorted(out, key=key)


def rho_star_vs_seeing(ds: xr.Dataset, frame: Any = None, linestyle_by: Optional[str] = None) -> Any:
    """Mean rho_star (outer fibers, science band) against the seeing: one panel per airmass,
    one line per loop setting (rate x delay, and any other swept parameter); the 1e-4
    requirement drawn; grid points without an ok run are gaps marked ``x``.  Each point is
    the mean over its ok seeds, with standard-error bars where it has several.

    ``linestyle_by``: a run coordinate (e.g. ``atmosphere_chromatic_shift``, the coordinate
    name of the config key ``atmosphere.chromatic_shift``) whose values are drawn as line
    styles solid, dashed, dotted, dash-dot in :func:`style_order` (the "full" value, e.g.
    ``True``, solid; the rest sorted); the colour stays that of the loop setting, the legend
    gets one grey entry per style, and the coordinate no longer separates the colours.  At
    most 4 values."""
    frame = runs_frame(ds) if frame is None else frame
    styles: List[Tuple[Any, str]] = [(None, "-")]
    if linestyle_by is not None:
        if linestyle_by not in frame or linestyle_by in _NOT_COORDS:
            raise ValueError(f"linestyle_by={linestyle_by!r} is not a run coordinate of the store; "
                             f"available: {', '.join(c for c in frame.columns if c not in _NOT_COORDS)}")
        order = style_order(frame[linestyle_by].tolist())
        if len(order) > len(LINESTYLES):
            raise ValueError(f"linestyle_by={linestyle_by!r} takes {len(order)} values; at most "
                             f"{len(LINESTYLES)} line styles")
        styles = list(zip(order, LINESTYLES))
    panels = sorted(frame[PANEL].unique()) if PANEL in frame else [None]
    keys = [k for k in line_keys(frame, X_SEEING, PANEL) if k != linestyle_by]
    fig, axes = _figure(len(panels))
    colors = _colors(len(_groups(frame, keys)))
    all_y = [rrec.RHO_STAR_REQUIREMENT]
    for ax, pv in zip(axes, panels):
        sub = frame if pv is None else frame[frame[PANEL] == pv]
        any_ok = False
        for c, (kv, g) in zip(colors, _groups(sub, keys)):
            labelled = False
            for sv, ls in styles:
                gs = g if sv is None else g[[_same(v, sv) for v in g[linestyle_by]]]
                if not len(gs):
                    continue
                xs, ys, es, xf = [], [], [], []
                for xv, gx in gs.groupby(X_SEEING, sort=True):
                    m, se = _nanmean_se(gx["rho_star"].to_numpy())
                    xs.append(float(xv)), ys.append(m), es.append(se)
                    if not np.isfinite(m) and gx["status"].isin([rrec.STATUS_DIVERGED, rrec.STATUS_FAILED]).any():
                        xf.append(float(xv))
                ys_a = np.asarray(ys)
                any_ok |= bool(np.isfinite(ys_a).any())
                all_y += list(ys_a[np.isfinite(ys_a)])
                ax.plot(xs, ys_a, color=c, marker="o", ms=4, lw=1.3, ls=ls,
                        label="_nolegend_" if labelled else describe_key(keys, kv))
                labelled = True
                es_a = np.asarray(es, float)
                if np.nanmax(es_a, initial=0) > 0:     # a seed ensemble: standard error of the mean
                    ax.errorbar(xs, ys_a, yerr=es_a, color=c, fmt="none", capsize=2, lw=1)
                if xf:
                    ax.plot(xf, [0.03] * len(xf), transform=ax.get_xaxis_transform(), linestyle="none",
                            marker="x", ms=8, mew=2, color=c, clip_on=False)
        ax.axhline(rrec.RHO_STAR_REQUIREMENT, color="k", ls="--", lw=1, label="requirement 1e-4")
        if len(styles) > 1:
            for sv, ls in styles:
                ax.plot([], [], color="0.35", ls=ls, lw=1.3, label=describe_key([linestyle_by], [sv]))
        ax.set_title(f"airmass {float(pv):g}" if pv is not None else "all runs")
        ax.set_xlabel("seeing at zenith, 500 nm [arcsec]")
        _condition_ticks(ax, sub, X_SEEING)
        if not any_ok:
            _no_data(ax, "no ok run in this panel\n(x: failed or diverged)")
    _share_y(axes)
    for ax in axes:
        _auto_log(ax, all_y)
        _sci(ax)
    axes[0].set_ylabel(f"rho_star, mean of outer fibers, {_wl_range_nm(ds)} [fraction]")
    _legend(fig, axes[0], failed=frame["status"].isin([rrec.STATUS_DIVERGED, rrec.STATUS_FAILED]).any())
    n_seeds = _seeds_text(ds, frame)
    fig.suptitle("star leak into the outer fibers against the seeing" + (f" ({n_seeds})" if n_seeds else ""))
    return fig


_NOT_COORDS = ("status", "reason", "label", "rho_star", "rho_planet", "strehl_730", "strehl", "wfe_nm", "t_rel")


def _same(a: Any, b: Any) -> bool:
    a = a.item() if isinstance(a, np.generic) else a
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def _seeds_text(ds: xr.Dataset, frame: Any) -> str:
    """``"mean ± s.e. of 3 seeds"`` when some grid point has >= 2 ok seeds, else ""."""
    ok = (frame["status"] == rrec.STATUS_OK).to_numpy()
    counts = [int(ok[idx].sum()) for idx in point_indices(ds, frame)]
    counts = [c for c in counts if c >= 2]
    if not counts:
        return ""
    lo, hi = min(counts), max(counts)
    return f"mean ± s.e. of {lo if lo == hi else f'{lo}-{hi}'} seeds"


def _share_y(axes: Sequence[Any]) -> None:
    """The same y limits on every panel (their union), so that panels compare at a glance."""
    lims = [ax.get_ylim() for ax in axes]
    if len(lims) > 1:
        lo, hi = min(l[0] for l in lims), max(l[1] for l in lims)
        for ax in axes:
            ax.set_ylim(lo, hi)


def _colors(n: int) -> List[Any]:
    if n <= 10:
        return [colormaps["tab10"](i) for i in range(max(n, 1))]
    cmap = colormaps["tab20"]
    return [cmap(i % 20) for i in range(n)]


def _legend(fig: Any, ax: Any, failed: bool = False) -> None:
    """Legend of ``ax``: inside it when short, else outside on the right of the figure."""
    handles, labels = ax.get_legend_handles_labels()
    if failed:
        handles.append(Line2D([], [], color="0.3", marker="x", linestyle="none", mew=2))
        labels.append("no ok run (failed / diverged): gap")
    if len(handles) <= 6:
        ax.legend(handles, labels, fontsize=7, loc="best")
    else:
        ncol = max(1, min(4, len(handles), int(fig.get_figwidth() / 2.6)))
        fig.set_figheight(fig.get_figheight() + 0.18 * math.ceil(len(handles) / ncol))
        fig.legend(handles, labels, fontsize=7, loc="outside lower center", ncol=ncol)


def _sci(ax: Any, axis: str = "y") -> None:
    """Scientific tick labels on a linear axis of small numbers (couplings)."""
    if (ax.get_yscale() if axis == "y" else ax.get_xscale()) == "linear":
        fmt = FuncFormatter(lambda v, _: "0" if v == 0 else f"{v:.3g}" if 1e-2 <= abs(v) < 1e3 else f"{v:.1e}")
        (ax.yaxis if axis == "y" else ax.xaxis).set_major_formatter(fmt)


def planet_vs_strehl(ds: xr.Dataset, frame: Any = None) -> Any:
    """rho_planet (mean of the outer fibers) against the long-exposure Strehl ratio, one point
    per grid point and science wavelength: the mean over the point's ok seeds, with x and y
    standard-error bars where a point has several; the 0.5 requirement drawn."""
    if "strehl" not in ds or ("rho_planet" not in ds and "rho_planet_mean" not in ds):
        raise FigureSkipped("the store has no strehl or rho_planet")
    frame = runs_frame(ds) if frame is None else frame
    ok = (frame["status"] == rrec.STATUS_OK).to_numpy()
    fig, (ax,) = _figure(1, width=6.0, height=4.4)
    wl = np.asarray(ds["wavelength"].values, dtype=float)
    st = np.asarray(ds["strehl"].values, dtype=float).reshape(ds.sizes["run"], -1)
    if "rho_planet" in ds:
        rp = np.asarray(outer_mean(ds, "rho_planet", wavelengths=False).transpose("run", "wavelength").values, float)
    else:
        rp = np.repeat(np.asarray(ds["rho_planet_mean"].values, float)[:, None], wl.size, axis=1)
    st, rp = np.where(ok[:, None], st, np.nan), np.where(ok[:, None], rp, np.nan)
    pts = [idx[ok[idx]] for idx in point_indices(ds, frame)]
    pts = [idx for idx in pts if idx.size]
    # (point, wavelength): mean and standard error over the point's ok seeds
    shape = (len(pts), wl.size)
    sx, sy, ex, ey = (np.full(shape, np.nan) for _ in range(4))
    for p, idx in enumerate(pts):
        sx[p], ex[p], _ = _seed_mean(st[idx])
        sy[p], ey[p], _ = _seed_mean(rp[idx])
    several = _has_se(ex) or _has_se(ey)

    cmap = colormaps["plasma"]
    for k, w in enumerate(wl):
        c = cmap(0.1 + 0.8 * k / max(wl.size - 1, 1))
        ax.plot(sx[:, k], sy[:, k], linestyle="none", marker="o", ms=5, color=c, alpha=0.85,
                label=f"{w * 1e9:.0f} nm")
        if several:
            ax.errorbar(sx[:, k], sy[:, k], xerr=np.nan_to_num(ex[:, k]), yerr=np.nan_to_num(ey[:, k]),
                        fmt="none", color=c, alpha=0.85, capsize=2, lw=0.9)
    ax.axhline(rrec.RHO_PLANET_REQUIREMENT, color="k", ls="--", lw=1, label="requirement 0.5")
    ax.set_xlabel("long-exposure Strehl ratio [fraction]")
    ax.set_ylabel("rho_planet, mean of outer fibers [fraction]")
    seeds = _seeds_text(ds, frame)
    ax.set_title("planet coupling against Strehl (per grid point and wavelength" +
                 (f";\n{seeds})" if seeds else ", ok runs)"))
    if not ok.any():
        _no_data(ax, "no ok run")
    else:
        _auto_log(ax, sx[np.isfinite(sx)], "x")
        _auto_log(ax, np.append(sy[np.isfinite(sy)], rrec.RHO_PLANET_REQUIREMENT), "y")
    ax.legend(fontsize=7, loc="best")
    return fig


def _point_runs(ds: xr.Dataset, run: str, frame: Any = None) -> Tuple[List[str], str]:
    """Run ids of the ok seeds of ``run``'s grid point (``run`` itself when the point has no
    ok run) and the title text ``"mean of N seeds"`` (\"\" for a single run)."""
    frame = runs_frame(ds) if frame is None else frame
    idx = point_of(ds, run, frame)
    ids = list(frame.index)
    ok = [ids[i] for i in idx if frame["status"].iat[int(i)] == rrec.STATUS_OK]
    if len(ok) >= 2:
        st = str(frame["status"].loc[run])
        return ok, f"mean of {len(ok)} seeds" + ("" if st == rrec.STATUS_OK else f" (this run: {st or 'not done'})")
    return (ok or [run]), ""


def point_couplings(ds: xr.Dataset, run: Optional[str] = None, frame: Any = None) -> Any:
    """rho_star of one grid point per fiber and per wavelength: left against wavelength (one
    line per outer fiber, their mean in black), right against the fiber (one line per
    wavelength, central fiber included).  The point is that of ``run`` (default: the first ok
    run), averaged over its ok seeds when it has several (the title says how many; the
    outer-fiber mean then has standard-error bars over the seeds).  ``frame``: an already
    computed ``runs_frame(ds)``."""
    if "rho_star" not in ds:
        raise FigureSkipped("the store has no per-fiber rho_star")
    run = run or select_run(ds)
    members, seeds = _point_runs(ds, run, frame)
    fig, (a1, a2) = _figure(2)
    one = ds.sel(run=run)
    status = str(one["status"].values) if "status" in one else rrec.STATUS_OK
    fig.suptitle(_run_title("rho_star per fiber and wavelength", ds, run, seeds), fontsize=10)
    a1.set_title("outer fibers against wavelength")
    a2.set_title("per fiber (0 = central)")
    wl_nm = np.asarray(ds["wavelength"].values, float) * 1e9
    fibers = np.asarray(ds["fiber"].values)
    outer = outer_fibers(ds)
    a1.set_xlabel("wavelength [nm]")
    a2.set_xlabel("fiber")
    a1.set_ylabel("rho_star [fraction of the star's light]")
    if not seeds and status != rrec.STATUS_OK:
        reason = str(one["reason"].values) if "reason" in one else ""
        for ax in (a1, a2):
            _no_data(ax, f"run {status}\n{reason[:80]}")
        return fig
    per_seed = np.asarray(ds["rho_star"].sel(run=members).transpose("run", "fiber", "wavelength").values, float)
    rs = _seed_mean(per_seed)[0]                                   # (fiber, wavelength)
    angles = (np.asarray(ds["fiber_angle_deg"].values, float) if "fiber_angle_deg" in ds.coords
              else np.full(fibers.size, np.nan))
    colors = _colors(int(outer.sum()))
    for c, f in zip(colors, np.flatnonzero(outer)):
        lab = f"fiber {fibers[f]}" + (f" ({angles[f]:.0f} deg)" if np.isfinite(angles[f]) else "")
        a1.plot(wl_nm, rs[f], marker="o", ms=3, lw=1, color=c, label=lab)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        outer_per_seed = np.nanmean(per_seed[:, outer], axis=1)    # (seed, wavelength)
    om, ose, _ = _seed_mean(outer_per_seed)
    a1.plot(wl_nm, om, color="k", lw=2.2, label="outer mean" + (" ± s.e." if seeds else ""))
    if seeds and _has_se(ose):
        a1.errorbar(wl_nm, om, yerr=np.nan_to_num(ose), fmt="none", color="k", capsize=3, lw=1.2)
    a1.axhline(rrec.RHO_STAR_REQUIREMENT, color="k", ls="--", lw=1, label="requirement 1e-4")
    _auto_log(a1, np.append(rs[outer], rrec.RHO_STAR_REQUIREMENT))
    _sci(a1)
    a1.legend(fontsize=7, ncol=2)

    cmap = colormaps["plasma"]
    for k, w in enumerate(wl_nm):
        a2.plot(fibers, rs[:, k], marker="o", ms=4, lw=1, color=cmap(0.1 + 0.8 * k / max(wl_nm.size - 1, 1)),
                label=f"{w:.0f} nm")
    a2.axhline(rrec.RHO_STAR_REQUIREMENT, color="k", ls="--", lw=1)
    a2.set_xticks(fibers)
    _auto_log(a2, np.append(rs, rrec.RHO_STAR_REQUIREMENT))
    a2.legend(fontsize=7)
    return fig


def integration_time_map(ds: xr.Dataset, frame: Any = None) -> Any:
    """Relative integration time (1 = the requirements met exactly) as a map: seeing along x,
    loop setting along y, one panel per airmass; cells without an ok run say why.  A cell is
    the mean over its grid point's ok seeds, written ``mean±se`` (standard error) when it has
    several."""
    frame = runs_frame(ds) if frame is None else frame
    panels = sorted(frame[PANEL].unique()) if PANEL in frame else [None]
    keys = line_keys(frame, X_SEEING, PANEL)
    rows = [kv for kv, _ in _groups(frame, keys)]
    xs = sorted(frame[X_SEEING].unique())
    cond = {}
    if "condition" in frame:
        for xv, g in frame.groupby(X_SEEING):
            names = g["condition"].unique()
            cond[xv] = str(names[0]) if len(names) == 1 else ""
    vals = np.full((len(panels), len(rows), len(xs)), np.nan)
    text = np.full(vals.shape, "", dtype=object)
    for p, pv in enumerate(panels):
        sub = frame if pv is None else frame[frame[PANEL] == pv]
        for r, (kv, g) in enumerate(_groups(sub, keys)):
            r = rows.index(kv)
            for xv, gx in g.groupby(X_SEEING):
                c = xs.index(xv)
                m, se, _ = mean_se(gx["t_rel"].to_numpy())
                vals[p, r, c] = m
                if np.isfinite(m):
                    text[p, r, c] = f"{m:.2g}±{se:.1g}" if np.isfinite(se) else f"{m:.2g}"
                else:
                    st = set(gx["status"])
                    text[p, r, c] = ("div" if rrec.STATUS_DIVERGED in st else
                                     "fail" if rrec.STATUS_FAILED in st else "n/a")
    fin = vals[np.isfinite(vals) & (vals > 0)]
    m = max(abs(math.log10(fin.min())), abs(math.log10(fin.max())), 0.3) if fin.size else 1.0
    norm = LogNorm(10 ** -m, 10 ** m)
    fig, axes = _figure(len(panels), width=max(3.0, 0.9 * len(xs) + 2.0), height=max(2.4, 0.55 * len(rows) + 1.6))

    cmap = colormaps["RdYlGn_r"].with_extremes(bad="0.75")
    mesh = None
    for p, (ax, pv) in enumerate(zip(axes, panels)):
        data = np.ma.masked_invalid(np.where(vals[p] > 0, vals[p], np.nan))
        mesh = ax.pcolormesh(np.arange(len(xs) + 1) - 0.5, np.arange(len(rows) + 1) - 0.5, data,
                             cmap=cmap, norm=norm, edgecolors="w", linewidth=0.5)
        for r in range(len(rows)):
            for c in range(len(xs)):
                if text[p, r, c]:
                    ax.text(c, r, text[p, r, c], ha="center", va="center", fontsize=7)
                else:
                    ax.text(c, r, "-", ha="center", va="center", fontsize=7, color="0.5")
        ax.set_xticks(range(len(xs)), [f"{x:g}\"" + (f"\n{cond.get(x)}" if cond.get(x) else "") for x in xs],
                      fontsize=7)
        ax.set_yticks(range(len(rows)), [describe_key(keys, kv) for kv in rows] if p == 0 else [], fontsize=7)
        ax.set_xlabel("seeing at zenith, 500 nm [arcsec]")
        ax.set_title(f"airmass {float(pv):g}" if pv is not None else "all runs")
    if mesh is not None:
        cb = fig.colorbar(mesh, ax=axes, shrink=0.9)
        cb.set_label("relative integration time [1] (1 = requirements)")
        if fin.size:   # the colours stay centred on 1; the bar shows only the data's range (and 1)
            lo, hi = min(float(fin.min()), 1.0) / 1.15, max(float(fin.max()), 1.0) * 1.15
            cb.ax.set_ylim(max(lo, norm.vmin), min(hi, norm.vmax))
            _log_ticks(cb.ax, "y")
    seeds = _seeds_text(ds, frame)
    fig.suptitle("integration time to a given SNR relative to the requirements" + (f" ({seeds})" if seeds else ""))
    return fig


def _psf_axis(ds: xr.Dataset, one: xr.Dataset, name: str) -> np.ndarray:
    if f"run_{name}" in one.coords or f"run_{name}" in one:
        return np.asarray(one[f"run_{name}"].values, float)
    return np.asarray(ds[name].values, float)


def psf(ds: xr.Dataset, run: Optional[str] = None, frame: Any = None) -> Any:
    """Long-exposure PSF at 730 nm of one grid point (log scale, normalised to the unaberrated
    peak) with its azimuthal mean profile; the ring of the outer fibers drawn.  The point is
    that of ``run`` (default: the first ok run); with several ok seeds the image is their mean
    (the title says how many) and the profile has standard-error bars over the seeds.
    ``frame``: an already computed ``runs_frame(ds)``."""
    if "psf_730" not in ds:
        raise FigureSkipped("the store has no psf_730")
    run = run or select_run(ds)
    members, seeds = _point_runs(ds, run, frame)
    one = ds.sel(run=run)
    fig, (a1, a2) = _figure(2)
    a1.set_title("PSF (log10)")
    a2.set_title("azimuthal mean")
    a1.set_xlabel("x [lambda/D at 730 nm]")
    a1.set_ylabel("y [lambda/D at 730 nm]")
    a2.set_xlabel("separation [lambda/D at 730 nm]")
    a2.set_ylabel("PSF / unaberrated peak [1]")
    ref = ds.sel(run=members[0])
    y, x = _psf_axis(ds, ref, "psf_y"), _psf_axis(ds, ref, "psf_x")
    keep_y, keep_x = np.isfinite(y), np.isfinite(x)
    imgs = []
    for r in members:                  # the seeds of a point share the config, hence the PSF axes
        m = ds.sel(run=r)
        ym, xm = _psf_axis(ds, m, "psf_y"), _psf_axis(ds, m, "psf_x")
        if not (np.array_equal(ym, y, equal_nan=True) and np.array_equal(xm, x, equal_nan=True)):
            continue               # never for seeds of one config; the title counts the images used
        imgs.append(np.asarray(m["psf_730"].transpose("psf_y", "psf_x").values, float)[np.ix_(keep_y, keep_x)])
    stack = np.stack(imgs)
    if seeds and len(imgs) != len(members):
        seeds = f"mean of {len(imgs)} of the {len(members)} ok seeds (the others have other PSF axes)"
    y, x = y[keep_y], x[keep_x]
    fig.suptitle(_run_title("long-exposure PSF at 730 nm", ds, run, seeds), fontsize=10)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        img = np.nanmean(stack, axis=0)
    status = str(one["status"].values) if "status" in one else rrec.STATUS_OK
    if (not seeds and status != rrec.STATUS_OK) or not np.isfinite(img).any():
        for ax in (a1, a2):
            _no_data(ax, f"run {status}: no PSF")
        return fig
    pos = img[np.isfinite(img) & (img > 0)]
    vmax = math.log10(pos.max()) if pos.size else 0.0
    vmin = max(vmax - 6.0, math.log10(pos.min())) if pos.size else -6.0
    vmin = min(vmin, vmax - 1.0)        # at least a decade: a flat image stays one flat colour
    if pos.size and pos.min() > 0.5 * pos.max():
        a1.text(0.5, 0.04, f"nearly flat: min/max = {pos.min() / pos.max():.6g}", transform=a1.transAxes,
                ha="center", color="k", fontsize=7)
    dx = (x[1] - x[0]) if x.size > 1 else 1.0
    dy = (y[1] - y[0]) if y.size > 1 else 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        im = a1.imshow(np.log10(img), origin="lower", cmap="inferno", vmin=vmin, vmax=vmax,
                       extent=(x[0] - dx / 2, x[-1] + dx / 2, y[0] - dy / 2, y[-1] + dy / 2))
    cb = fig.colorbar(im, ax=a1, shrink=0.85)
    cb.set_label("log10 PSF / unaberrated peak")
    sep = _fiber_separation_lod(ds, run)

    a1.add_patch(Circle((0, 0), sep, fill=False, ec="c", ls="--", lw=1))
    a1.text(0, -sep, "outer fibers", color="c", fontsize=7, ha="center", va="top")
    xx, yy = np.meshgrid(x, y)
    r = np.hypot(xx, yy).ravel()
    dr = max(abs(dx), 1e-9)
    bins = np.arange(0, r.max() + dr, dr)
    idx = np.digitize(r, bins)

    def profile(im2: np.ndarray) -> np.ndarray:
        v = im2.ravel()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return np.array([np.nanmean(v[idx == k]) if np.any(idx == k) else np.nan for k in range(1, bins.size)])

    prof = profile(img)
    centers = 0.5 * (bins[1:] + bins[:-1])
    a2.plot(centers, prof, color="k", lw=1.2, label="mean of the seeds" if seeds else "_nolegend_")
    if seeds:
        _, pse, _ = _seed_mean(np.stack([profile(im2) for im2 in stack]))
        if _has_se(pse):
            a2.errorbar(centers, prof, yerr=np.nan_to_num(pse), fmt="none", color="k", capsize=2, lw=0.9)
    a2.axvline(sep, color="c", ls="--", lw=1, label=f"outer fibers ({sep:g} lambda/D)")
    a2.set_yscale("log") if (np.nanmax(prof) > 0 and _spans_decades(prof)) else None
    a2.legend(fontsize=7)
    return fig


def _fiber_separation_lod(ds: xr.Dataset, run: str) -> float:
    try:
        i = str_values(ds["run"].values).index(run)
        cfg = load_config_yaml(str_values(ds["config_yaml"].values)[i])
        return float(cfg["piaan"]["fiber_separation_lod"])
    except (KeyError, ValueError, TypeError, IndexError):   # an old store without it: the default
        return 2.0


def _point_styles(cmp: xr.Dataset) -> Tuple[List[Tuple[str, Any, str, float]], Dict[str, Any]]:
    """Per run of ``cmp``: (legend group, colour, marker, marker size); colour = condition,
    marker = loop setting (rate, delay, gain ...), size = airmass. And the legend entries."""
    n = cmp.sizes["run"]
    col = lambda name: (str_values(cmp[name].values) if name in cmp.coords else [""] * n)
    frame = pd.DataFrame({k: (np.asarray(cmp[k].values) if k in cmp.coords else np.full(n, np.nan))
                          for k in ("seeing_arcsec", "airmass", "rate_hz", "delay_frames", "gain")})
    frame["condition"] = col("condition")
    keys = [k for k in ("rate_hz", "delay_frames", "gain") if frame[k].nunique() > 1]
    loops = [tuple(r) for r in frame[keys].itertuples(index=False)] if keys else [()] * n
    conds = sorted(set(frame["condition"]), key=lambda c: (len(c), c))
    loop_set = sorted(set(loops))
    air = np.asarray(frame["airmass"], float)
    air_set = sorted({float(a) for a in air if np.isfinite(a)})
    colors = _colors(len(conds))
    markers = "osD^v<>phX*P"
    size = {a: 4.0 + 3.0 * k for k, a in enumerate(air_set)}
    styles = []
    for i in range(n):
        c = colors[conds.index(frame["condition"][i])]
        m = markers[loop_set.index(loops[i]) % len(markers)]
        styles.append((frame["condition"][i], c, m, size.get(float(air[i]), 5.0)))
    legend: Dict[str, Any] = {}
    for c, cn in zip(colors, conds):
        legend[cn or "all"] = Line2D([], [], color=c, marker="o", linestyle="none")
    if len(loop_set) > 1:
        for k, lv in enumerate(loop_set):
            legend[describe_key(keys, lv)] = Line2D([], [], color="0.35", marker=markers[k % len(markers)],
                                                    linestyle="none", mfc="none")
    if len(air_set) > 1:
        for a in air_set:
            legend[f"airmass {a:g}"] = Line2D([], [], color="0.35", marker="o", linestyle="none", ms=size[a])
    return styles, legend


def _cmp_points(cmp: xr.Dataset) -> List[np.ndarray]:
    """Grid points of a Fourier comparison: its runs grouped by every run coordinate but
    the seed (:func:`tables.point_indices`)."""
    n = cmp.sizes["run"]
    frame = pd.DataFrame({c: np.asarray(cmp[c].values) for c in run_coord_names(cmp)}, index=range(n))
    return point_indices(cmp, frame)


def e2e_vs_fourier(ds: xr.Dataset, comparison: Optional[xr.Dataset] = None) -> Any:
    """End-to-end against the Fourier model at the same configurations
    (:func:`ristretto_grid.fourier.compare.compare_with_fourier`): rho_star, Strehl and WFE;
    colour = condition, marker = loop setting, marker size = airmass (so an outlier can be
    traced to its grid point).  One point per grid point: the end-to-end value is the mean
    over its ok seeds, with standard-error bars (y) where it has several; the Fourier value
    does not depend on the seed (the model is deterministic, the seed enters only its
    provenance), so it is the one value of the point's runs."""
    cmp = comparison if comparison is not None else fourier_comparison(ds)
    e = lambda q: np.asarray(cmp[f"{q}_e2e"].values, float)
    f = lambda q: np.asarray(cmp[f"{q}_fourier"].values, float)
    both = np.isfinite(e("rho_star_mean")) & np.isfinite(f("rho_star_mean"))
    if not both.any():
        raise FigureSkipped("no run has both an end-to-end and a Fourier result")
    fig, axes = _figure(3, width=4.0)
    styles, legend = _point_styles(cmp)
    points = _cmp_points(cmp)
    n_seeds: List[int] = []
    panels = [("rho_star_mean", "rho_star, outer mean [fraction]", "rho_star"),
              ("strehl", "Strehl per wavelength [fraction]", "Strehl"),
              ("wfe_nm", "residual WFE RMS [nm]", "residual WFE")]
    for ax, (q, label, title) in zip(axes, panels):
        ve, vf = e(q), f(q)
        ve = ve.reshape(ve.shape[0], -1)
        vf = vf.reshape(vf.shape[0], -1)
        pair = np.isfinite(ve) & np.isfinite(vf)
        ve, vf = np.where(pair, ve, np.nan), np.where(pair, vf, np.nan)
        ax.set_title(f"{title}: e2e vs Fourier")
        ax.set_xlabel(f"Fourier: {label}")
        ax.set_ylabel(f"end-to-end: {label}")
        if not pair.any():
            _no_data(ax, "no pair")
            continue
        # (point, element): e2e mean and standard error over the seeds, the Fourier value
        pe, pse, pn = (np.stack(a) for a in zip(*[_seed_mean(ve[idx]) for idx in points]))
        pf = np.stack([_seed_mean(vf[idx])[0] for idx in points])
        n_seeds += [int(k) for k in pn.ravel() if k >= 2]
        for p, idx in enumerate(points):
            _, c, m, ms = styles[int(idx[0])]
            k = np.isfinite(pe[p]) & np.isfinite(pf[p])
            if k.any():
                ax.plot(pf[p][k], pe[p][k], linestyle="none", marker=m, ms=ms, color=c, alpha=0.8)
                if _has_se(pse[p][k]):
                    ax.errorbar(pf[p][k], pe[p][k], yerr=np.nan_to_num(pse[p][k]), fmt="none", color=c,
                                alpha=0.8, capsize=2, lw=0.9)
        ok = np.isfinite(pe) & np.isfinite(pf)
        xe, xf = pe[ok], pf[ok]
        lo, hi = float(min(xe.min(), xf.min())), float(max(xe.max(), xf.max()))
        log = _spans_decades([lo, hi]) and lo > 0
        if log:
            ax.set_xscale("log")
            ax.set_yscale("log")
        pad = 0.05 * (hi - lo) if hi > lo else 0.05 * abs(hi) + 1e-12
        one = [lo / 1.1, hi * 1.1] if log else [lo - pad, hi + pad]
        ax.plot(one, one, color="k", lw=0.8, ls="--", label="1:1")
        if log:
            _log_ticks(ax, "x")
            _log_ticks(ax, "y")
        ratio = np.nanmedian(xe / xf) if np.all(xf != 0) else math.nan
        _sci(ax, "x") if q == "rho_star_mean" else None
        _sci(ax, "y") if q == "rho_star_mean" else None
        ax.legend(fontsize=7, title=f"median e2e/Fourier {ratio:.3g}", title_fontsize=7, loc="best")
    if legend:
        fig.legend(list(legend.values()), list(legend.keys()), fontsize=7, loc="outside right upper",
                   title="colour: condition\nmarker: loop\nsize: airmass", title_fontsize=7)
    seeds = ""
    if n_seeds:
        lo_n, hi_n = min(n_seeds), max(n_seeds)
        seeds = f" (e2e: mean ± s.e. of {lo_n if lo_n == hi_n else f'{lo_n}-{hi_n}'} seeds)"
    fig.suptitle("end-to-end simulation against the Fourier model at the same configurations" + seeds)
    return fig


def fourier_comparison(ds: xr.Dataset) -> xr.Dataset:
    """compare_with_fourier on the ok end-to-end runs of a store (FigureSkipped when none)."""
    st = np.asarray(str_values(ds["status"].values))
    mask = st == rrec.STATUS_OK
    if "model" in ds.coords:
        mask &= np.asarray(str_values(ds["model"].values)) == "e2e"
    if not mask.any():
        raise FigureSkipped("no ok end-to-end run")
    try:
        # local: the Fourier model, a heavy import, loads only when its terms are asked for
        from ..fourier.compare import compare_with_fourier
    except ImportError as exc:   # pragma: no cover - the Fourier package is part of the project
        raise FigureSkipped(f"the Fourier model is not available ({exc})") from exc
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return compare_with_fourier(ds.isel(run=np.flatnonzero(mask)))


# --------------------------------------------------------------------------- focal plane and PSD
def _config_of(ds: xr.Dataset, run: str) -> Dict[str, Any]:
    i = str_values(ds["run"].values).index(run)
    return load_config_yaml(str_values(ds["config_yaml"].values)[i])


def _control_radius_lod(ds: xr.Dataset, run: str) -> float:
    """The HODM's control radius [lambda/D]: (actuators across - 1) / 2."""
    try:
        return 0.5 * (int(_config_of(ds, run)["fidelity"]["hodm_actuators"]) - 1)
    except (KeyError, ValueError, TypeError, IndexError):
        return 20.0


def _point_stack(ds: xr.Dataset, members: Sequence[str], name: str) -> np.ndarray:
    """(n_seeds, ...) values of ``name`` of the ok seeds ``members`` (NaN-free ones)."""
    return np.stack([np.asarray(ds[name].sel(run=r).values, float) for r in members])


def coronagraph_psf(ds: xr.Dataset, run: Optional[str] = None, frame: Any = None) -> Any:
    """Long-exposure perfect-coronagraph PSF at every science wavelength of one grid point
    (log scale, normalised to the unaberrated peak, axes in lambda/D of each wavelength), the
    HODM's control region (square, (n_act - 1)/2 lambda/D) and the fibers' ring (2 lambda0/D)
    marked; the mean over the point's ok seeds."""
    if "psf_coronagraph" not in ds:
        raise FigureSkipped("the store has no psf_coronagraph")
    run = run or select_run(ds)
    members, seeds = _point_runs(ds, run, frame)
    one = ds.sel(run=members[0])
    ax0 = _psf_axis(ds, one, "focal_x")
    wl = np.asarray(ds["wavelength"].values, float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        img = np.nanmean(_point_stack(ds, members, "psf_coronagraph"), axis=0)      # (wavelength, y, x)
    nw = wl.size
    fig, axes = _figure(nw, width=3.4, height=3.2, ncols=min(nw, 5))
    axes = np.atleast_1d(axes).ravel()
    fig.suptitle(_run_title("long-exposure perfect-coronagraph PSF", ds, run, seeds), fontsize=10)
    rc = _control_radius_lod(ds, run)
    sep0 = _fiber_separation_lod(ds, run)
    lam0 = 730e-9
    if not np.isfinite(img).any():
        for ax in axes[:nw]:
            _no_data(ax, "no coronagraphic PSF")
        return fig
    pos = img[np.isfinite(img) & (img > 0)]
    vmax = math.log10(pos.max())
    vmin = max(vmax - 5.0, math.log10(pos.min()))
    for i, ax in enumerate(axes[:nw]):
        s = lam0 / wl[i]                                   # lambda0/D -> lambda/D at wl[i]
        x = ax0 * s
        d = (x[1] - x[0]) if x.size > 1 else 1.0
        with np.errstate(divide="ignore", invalid="ignore"):
            im = ax.imshow(np.log10(img[i]), origin="lower", cmap="inferno", vmin=vmin, vmax=vmax,
                           extent=(x[0] - d / 2, x[-1] + d / 2, x[0] - d / 2, x[-1] + d / 2))
        ax.add_patch(Rectangle((-rc, -rc), 2 * rc, 2 * rc, fill=False, ec="w", ls=":", lw=1))
        ax.add_patch(Circle((0, 0), sep0 * s, fill=False, ec="c", ls="--", lw=1))
        ax.set_title(f"{wl[i] * 1e9:.0f} nm", fontsize=9)
        ax.set_xlabel(f"x [lambda/D at {wl[i] * 1e9:.0f} nm]", fontsize=8)
        if i == 0:
            ax.set_ylabel("y [lambda/D]", fontsize=8)
    cb = fig.colorbar(im, ax=list(axes[:nw]), shrink=0.8)
    cb.set_label("log10 PSF / unaberrated peak")
    axes[0].text(0.02, 0.02, f"dotted: control region +-{rc:g} lambda/D\ndashed: fibers ({sep0:g} lambda0/D)",
                 transform=axes[0].transAxes, color="w", fontsize=6, va="bottom")
    return fig


def contrast_curves(ds: xr.Dataset, run: Optional[str] = None, frame: Any = None) -> Any:
    """Raw contrast (azimuthal mean of the coronagraphic PSF / unaberrated peak) against
    separation per science wavelength of one grid point: the mean over its ok seeds with the
    standard error as a band, the azimuthal maximum dotted, the rho_star requirement (1e-4)
    and the fibers' separation marked."""
    if "contrast_mean" not in ds:
        raise FigureSkipped("the store has no contrast_mean")
    run = run or select_run(ds)
    members, seeds = _point_runs(ds, run, frame)
    one = ds.sel(run=members[0])
    sep = _psf_axis(ds, one, "separation")
    wl = np.asarray(ds["wavelength"].values, float)
    m, se, _ = _seed_mean(_point_stack(ds, members, "contrast_mean"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        mx = np.nanmean(_point_stack(ds, members, "contrast_max"), axis=0)
    fig, (a1,) = _figure(1, width=6.4, height=4.4)
    fig.suptitle(_run_title("contrast (perfect coronagraph)", ds, run, seeds), fontsize=8)
    if not np.isfinite(m).any():
        _no_data(a1, "no contrast curve")
        return fig
    cols = _colors(wl.size)
    for i in range(wl.size):
        a1.plot(sep, m[i], color=cols[i], lw=1.3, label=f"{wl[i] * 1e9:.0f} nm")
        if _has_se(se[i]):
            a1.fill_between(sep, m[i] - np.nan_to_num(se[i]), m[i] + np.nan_to_num(se[i]), color=cols[i], alpha=0.25, lw=0)
        a1.plot(sep, mx[i], color=cols[i], lw=0.6, ls=":")
    a1.axhline(rrec.RHO_STAR_REQUIREMENT, color="r", ls="--", lw=1, label="requirement (1e-4)")
    sep0 = _fiber_separation_lod(ds, run)
    a1.axvline(sep0, color="c", ls="--", lw=1, label=f"fibers ({sep0:g} lambda0/D)")
    rc = _control_radius_lod(ds, run)
    a1.axvline(rc, color="0.5", ls=":", lw=1, label=f"control radius ({rc:g} lambda0/D at 730 nm)")
    a1.set_yscale("log")
    a1.set_xlim(0, float(np.nanmax(sep)))
    a1.set_xlabel("separation [lambda0/D, lambda0 = 730 nm]")
    a1.set_ylabel("contrast [1] (solid: azimuthal mean, dotted: max)")
    top = a1.secondary_xaxis("top", functions=(lambda v: v * 18.8219, lambda v: v / 18.8219))
    top.set_xlabel("separation [mas]")
    a1.legend(fontsize=7, ncol=2)
    return fig


def residual_psd(ds: xr.Dataset, run: Optional[str] = None, frame: Any = None) -> Any:
    """Azimuthal spatial PSD of the residual OPD (end to end, mean over the point's ok seeds)
    at the R-WFS wavelength and at 730 nm, beside the Fourier model's terms of the same
    configuration: the figure from which the dominant term at each frequency is read."""
    if "residual_psd" not in ds:
        raise FigureSkipped("the store has no residual_psd")
    run = run or select_run(ds)
    members, seeds = _point_runs(ds, run, frame)
    one = ds.sel(run=members[0])
    k = _psf_axis(ds, one, "spatial_freq")
    e2e, e2e_se, _ = _seed_mean(_point_stack(ds, members, "residual_psd"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        four = np.nanmean(_point_stack(ds, members, "fourier_psd"), axis=0) if "fourier_psd" in ds else None
    wl_psd = _psf_axis(ds, one, "psd_wavelength")
    n = e2e.shape[0]
    fig, axes = _figure(n, width=5.0, height=4.2)
    axes = np.atleast_1d(axes).ravel()
    fig.suptitle(_run_title("residual OPD PSD: end to end vs Fourier terms", ds, run, seeds), fontsize=10)
    styles = {"fitting": ("tab:gray", "-"), "aliasing": ("tab:purple", "-"), "servo_lag": ("tab:blue", "-"),
              "noise": ("tab:green", "-"), "dar": ("tab:orange", "-"), "chromatism": ("tab:brown", "-"),
              "servo_dar": ("tab:pink", ":"), "total": ("k", "--")}
    rc = _control_radius_lod(ds, run)
    good = k > 0
    if not np.isfinite(e2e).any():
        for ax in axes[:n]:
            _no_data(ax, "no residual PSD")
        return fig
    for j, ax in enumerate(axes[:n]):
        ax.plot(k[good], e2e[j][good], color="r", lw=1.6, label="end to end")
        if _has_se(e2e_se[j]):
            ax.fill_between(k[good], (e2e[j] - np.nan_to_num(e2e_se[j]))[good], (e2e[j] + np.nan_to_num(e2e_se[j]))[good],
                            color="r", alpha=0.25, lw=0)
        if four is not None:
            for t, name in enumerate(rrec.PSD_TERMS):
                v = four[t, j][good]
                if name == "servo_dar":
                    v = np.abs(v)
                if np.isfinite(v).any() and np.nanmax(v) > 0:
                    c, ls = styles[name]
                    ax.plot(k[good], v, color=c, ls=ls, lw=1.0, label=("|servo_dar|" if name == "servo_dar" else name))
        ax.axvspan(1.5, 2.5, color="c", alpha=0.12, lw=0, label="rho_star band (1.5-2.5)")
        ax.axvline(rc, color="0.5", ls=":", lw=1)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("spatial frequency [cycles per pupil]")
        ax.set_ylabel("OPD PSD [m^2 / (cycles/m)^2]")
        ax.set_title(f"{wl_psd[j] * 1e9:.0f} nm", fontsize=9)
        pos = e2e[j][good][np.isfinite(e2e[j][good]) & (e2e[j][good] > 0)]
        if pos.size:
            ax.set_ylim(pos.min() * 1e-2, pos.max() * 10)
    axes[0].legend(fontsize=6, ncol=2)
    return fig


def temporal_psd(ds: xr.Dataset, run: Optional[str] = None, frame: Any = None) -> Any:
    """Temporal PSDs of the loop's modal measurements per mode bin of one grid point (mean
    over its ok seeds, standard-error band), with the integrator's |E(f)|^2 of the bin on the
    right axis: vibration peaks and the servo bump are read here."""
    if "temporal_psd" not in ds:
        raise FigureSkipped("the store has no temporal_psd")
    run = run or select_run(ds)
    members, seeds = _point_runs(ds, run, frame)
    one = ds.sel(run=members[0])
    f = _psf_axis(ds, one, "temporal_freq")
    m, se, _ = _seed_mean(_point_stack(ds, members, "temporal_psd"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        e2 = np.nanmean(_point_stack(ds, members, "rejection2"), axis=0) if "rejection2" in ds else None
    n = m.shape[0]
    labels = [f"{lo}-{hi}" for lo, hi in rrec.TEMPORAL_MODE_BINS]
    for name in ("mode_bin", "run_mode_bin"):  # the run's own bins (a run with petal modes has a petal bin)
        if name in one.variables and one[name].dims == ("mode_bin",):
            labels = str_values(one[name].values)
            break
    labels = (list(labels) + [f"bin {j + 1}" for j in range(len(labels), n)])[:n]
    fig, axes = _figure(n, width=4.9, height=3.6)
    fig.suptitle(_run_title("temporal PSD of the modal measurements", ds, run, seeds), fontsize=9)
    good = f > 0
    for j, ax in enumerate(axes[:n]):
        if not np.isfinite(m[j]).any():
            _no_data(ax, "no temporal PSD")
            continue
        ax.plot(f[good], m[j][good], color="k", lw=1.2, label="measured")
        if _has_se(se[j]):
            ax.fill_between(f[good], (m[j] - np.nan_to_num(se[j]))[good], (m[j] + np.nan_to_num(se[j]))[good],
                            color="k", alpha=0.2, lw=0)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("frequency [Hz]")
        ax.set_ylabel("PSD [m^2 / Hz]")
        ax.set_title("petal modes" if labels[j] == "petal" else f"modes {labels[j]}", fontsize=9)
        if e2 is not None:
            a2 = ax.twinx()
            a2.plot(f[good], e2[j][good], color="tab:blue", ls="--", lw=1.0, label="|E(f)|^2 (right axis)")
            if j == 0:
                h1, l1 = ax.get_legend_handles_labels()
                h2, l2 = a2.get_legend_handles_labels()
                ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="lower right")
            a2.set_yscale("log")
            a2.set_ylabel("|E(f)|^2 (dashed)", color="tab:blue")
    return fig


# --------------------------------------------------------------------------- all of them
FIGURES = ("rho_star_vs_seeing", "rho_planet_vs_strehl", "point_couplings", "integration_time_map",
           "psf_730", "e2e_vs_fourier", "coronagraph_psf", "contrast_curves", "residual_psd",
           "temporal_psd")


def make_figures(ds: xr.Dataset, out_dir: Any, run: Optional[str] = None,
                 sel: Optional[Mapping[str, Any]] = None, fourier: bool = True, dpi: int = 110,
                 only: Optional[Sequence[str]] = None, linestyle_by: Optional[str] = None) -> Dict[str, str]:
    """Write the figures of :data:`FIGURES` as PNG into ``out_dir``.

    ``run`` / ``sel`` choose the run of the per-run figures (:func:`select_run`);
    ``fourier=False`` leaves out the Fourier comparison; ``linestyle_by``: as in
    :func:`rho_star_vs_seeing`.  Returns name -> written path, or
    ``"skipped: why"`` for a figure the store has nothing for.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frame = runs_frame(ds)
    chosen = select_run(ds, run, sel) if ds.sizes.get("run", 0) else None
    makers: Dict[str, Callable[[], Any]] = {
        "rho_star_vs_seeing": lambda: rho_star_vs_seeing(ds, frame, linestyle_by=linestyle_by),
        "rho_planet_vs_strehl": lambda: planet_vs_strehl(ds, frame),
        "point_couplings": lambda: point_couplings(ds, chosen, frame),
        "integration_time_map": lambda: integration_time_map(ds, frame),
        "psf_730": lambda: psf(ds, chosen, frame),
        "e2e_vs_fourier": lambda: e2e_vs_fourier(ds),
        "coronagraph_psf": lambda: coronagraph_psf(ds, chosen, frame),
        "contrast_curves": lambda: contrast_curves(ds, chosen, frame),
        "residual_psd": lambda: residual_psd(ds, chosen, frame),
        "temporal_psd": lambda: temporal_psd(ds, chosen, frame),
    }
    result: Dict[str, str] = {}
    for name in only or FIGURES:
        if name == "e2e_vs_fourier" and not fourier:
            result[name] = "skipped: --no-fourier"
            continue
        try:
            fig = makers[name]()
        except FigureSkipped as exc:
            result[name] = f"skipped: {exc}"
            continue
        path = out / f"{name}.png"
        fig.savefig(path, dpi=dpi)
        result[name] = str(path)
    return result
