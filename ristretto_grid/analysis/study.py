"""The study of a grid (``ristretto-grid study``, ``pipelines/study``): the paper60 grid with the
ablation variants full / no chromatic pupil shift / no noise over several seeds (``conf/grid/study.yaml``)
in one store, and from it a folder with the figure set and a Markdown report.

Per grid point (the runs that share every run coordinate but the seed and the ablation switches)
the report gives rho_star and the residual WFE of the full model, mean and standard error over the
seeds, and two terms attributed **by removal**, paired seed by seed (same phase screens and
noise streams) as in :mod:`ristretto_grid.analysis.budget`:

* ``noise`` = full - no_noise (photon, excess and read noise of both sensors);
* ``dar`` = full - no_dar (the chromatic pupil shift between sensing and science);
* ``rest`` = full - noise - dar: servo lag, sensor non-linearity and aliasing, chromatism of
  the index, fitting and the PIAAN's own leak (``ristretto-grid budget`` splits it further at
  one configuration).

For rho_star the differences are linear (coupled powers add, to first order); for the WFE at
730 nm (from the long-exposure Strehl, so it sees the DAR and chromatism) they are in
quadrature, ``sign(d) sqrt(|full^2 - variant^2|)``. The terms interact (noise and DAR share
the loop), so noise + dar + rest is full by construction but ``rest`` is not a measured term.

Beside each term, the Fourier model's term of the same configuration (``fourier/``,
``wfe_term_nm`` at 730 nm: noise, dar, and the rest in quadrature).
"""
from __future__ import annotations

import datetime as _dt
import json
import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .. import record as rrec
from .budget import (KEYS as BUDGET_KEYS, _FULL as BUDGET_FULL, _per_run, _pm, _stat, _truth, fourier_terms,
                     removal)
from . import figures as F
from . import lwe as L
from . import lwe_scan as S
from . import lwe_sensors as LS
from ..grid.expand import coord_name
from ..grid.store import load_config_yaml
from .figures import _colors
from .tables import describe_key, run_coord_names, str_values

#: The ablation switches of the study and their value in each variant (conf/grid/study.yaml).
KEYS = ("atmosphere.chromatic_shift", "noise.rwfs", "noise.bwfs")
VARIANTS: Dict[str, Dict[str, bool]] = {
    "full": {"atmosphere.chromatic_shift": True, "noise.rwfs": True, "noise.bwfs": True},
    "no_dar": {"atmosphere.chromatic_shift": False, "noise.rwfs": True, "noise.bwfs": True},
    "no_noise": {"atmosphere.chromatic_shift": True, "noise.rwfs": False, "noise.bwfs": False},
}
#: (term, the variant that removes it, what it is)
TERMS = (("noise", "no_noise", "photon + excess + read noise of both sensors"),
         ("dar", "no_dar", "chromatic pupil shift between sensing and science"))
#: Fourier terms that make up "rest" (in quadrature) beside the e2e rest.
FOURIER_REST = ("fitting", "aliasing", "servo_lag", "chromatism", "servo_dar")
FIGURES = ("rho_star_vs_seeing", "budget_per_point", "e2e_vs_fourier_terms", "integration_time_map",
           "e2e_vs_fourier", "lwe")
#: The per-point figures of ``ristretto-grid plot`` drawn for each loop setting at its
#: representative point (:func:`representative_runs`), with what each shows.
POINT_FIGURES = (("coronagraph_psf", "perfect-coronagraph PSF per wavelength (log scale, lambda/D of each "
                  "wavelength; dotted: the HODM's control region, dashed: the fibers' ring)"),
                 ("contrast_curves", "raw contrast per wavelength, mean ± standard error over the seeds "
                  "(dotted: azimuthal maximum; red: the 1e-4 requirement)"),
                 ("residual_psd", "spatial PSD of the residual OPD against the Fourier model's terms "
                  "(shaded: rho_star's band, 1.5-2.5 cycles per pupil)"),
                 ("temporal_psd", "temporal PSDs of the modal measurements per mode bin with the "
                  "integrator's |E(f)|^2 (dashed, right axis)"))
#: The run coordinates that make a loop setting, and the representative point of each.
LOOP_COORDS = ("rate_hz", "delay_frames", "gain")
REPRESENTATIVE = {"condition": "p50", "airmass": 1.25}
_METRICS = ("rho_star_mean", "wfe_nm", "wfe_low_order_nm")


def _coord(key: str) -> str:
    return coord_name(key)


def study_variants(ds: Any) -> List[Optional[str]]:
    """The study variant of every run of ``ds`` (None: none of :data:`VARIANTS`). A store without
    an ablation coordinate has that switch at its full value; a run with any other switch of the
    error budget (:data:`ristretto_grid.analysis.budget.KEYS`, e.g. an ideal sensor) away from its
    full value is none of them, so a ``ristretto-grid budget`` store reports as a study too."""
    n = ds.sizes["run"]
    cols = {}
    for k in set(KEYS) | set(BUDGET_FULL):
        c = _coord(k)
        full = VARIANTS["full"].get(k, BUDGET_FULL.get(k))
        cols[k] = [_truth(v) for v in np.asarray(ds[c].values).tolist()] if c in ds.coords else [full] * n
    others = [k for k in BUDGET_FULL if k not in KEYS]
    out: List[Optional[str]] = []
    for i in range(n):
        if any(cols[k][i] != BUDGET_FULL[k] for k in others):
            out.append(None)
            continue
        got = {k: cols[k][i] for k in KEYS}
        out.append(next((name for name, v in VARIANTS.items() if v == got), None))
    return out


def point_columns(ds: Any) -> List[str]:
    """Run coordinates that name a grid point of the study: all but the seed and the switches."""
    skip = {"seed", *(_coord(k) for k in KEYS), *(_coord(k) for k in BUDGET_KEYS)}
    return [c for c in run_coord_names(ds) if c not in skip]


@dataclass
class PointBudget:
    """One grid point: its coordinates, the seeds of its full runs, the statuses of all its runs,
    and per metric (:data:`_METRICS`) the full model's and each term's mean / SE over seeds."""

    coords: Dict[str, Any]
    seeds: List[int]
    runs: Dict[str, List[Tuple[int, str, str]]]        # variant -> [(seed, status, reason)]
    full: Dict[str, Any]
    terms: Dict[str, Dict[str, Any]]
    wavelengths_m: Sequence[float] = (730e-9,)
    config: Optional[Dict[str, Any]] = None
    fourier: Optional[Dict[str, Any]] = None

    def label(self, keys: Sequence[str]) -> str:
        return describe_key(list(keys), [self.coords[k] for k in keys])


def point_budgets(ds: Any) -> List[PointBudget]:
    """Per grid point of a study store: full, noise and dar (mean and SE, paired by seed), in
    store order."""
    names = study_variants(ds)
    cols = point_columns(ds)
    n = ds.sizes["run"]
    colvals = {c: np.asarray(ds[c].values).tolist() for c in cols}
    status = str_values(ds["status"].values)
    reason = str_values(ds["reason"].values) if "reason" in ds else [""] * n
    seeds = [int(s) for s in np.asarray(ds["seed"].values).tolist()] if "seed" in ds.coords else [0] * n
    cfg_text = str_values(ds["config_yaml"].values) if "config_yaml" in ds else [""] * n
    wl = [float(w) for w in np.asarray(ds["wavelength"].values, float)]
    groups: Dict[tuple, List[int]] = {}
    for i in range(n):
        if names[i] is None:
            continue
        groups.setdefault(tuple(colvals[c][i] for c in cols), []).append(i)
    out = []
    for key, idx in groups.items():
        runs: Dict[str, List[Tuple[int, str, str]]] = {}
        per: Dict[str, Dict[int, Dict[str, np.ndarray]]] = {}
        config = None
        for i in idx:
            runs.setdefault(names[i], []).append((seeds[i], status[i], reason[i]))
            if names[i] == "full" and config is None and cfg_text[i]:
                try:
                    config = load_config_yaml(cfg_text[i])
                except Exception:   # noqa: BLE001 - an old store: no Fourier column for this point
                    config = None
            if status[i] == rrec.STATUS_OK:
                per.setdefault(names[i], {})[seeds[i]] = _per_run(ds, i)
        full_runs = per.get("full", {})
        full = {m: _stat(np.stack([r[m] for r in full_runs.values()])) if full_runs else None for m in _METRICS}
        terms: Dict[str, Dict[str, Any]] = {}
        for term, v, _ in TERMS:
            d = removal(full_runs, per.get(v, {}), _METRICS)
            if d is not None:
                terms[term] = d
        out.append(PointBudget(dict(zip(cols, key)), sorted(full_runs), runs, full, terms, wl, config))
    return out


def add_fourier(points: Sequence[PointBudget], log: Callable[[str], None] = lambda s: None) -> None:
    """The Fourier model's terms of every point's full configuration."""
    for k, p in enumerate(points):
        if p.config is None:
            continue
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                p.fourier = fourier_terms(p.config)
        except Exception as exc:   # noqa: BLE001 - one point without its Fourier column, said
            log(f"study: the Fourier model failed at {p.coords}: {type(exc).__name__}: {exc}")
        if (k + 1) % 20 == 0:
            log(f"study: Fourier model at {k + 1}/{len(points)} grid points")


def _f730(p: PointBudget, term: str) -> float:
    """A Fourier term at 730 nm [nm] (``rest``: the others in quadrature; ``total``: wfe_nm)."""
    if not p.fourier:
        return math.nan
    wt = p.fourier["wfe_term_nm"]
    j = int(np.argmin(np.abs(np.asarray(p.wavelengths_m, float) - 730e-9)))
    if term == "rest":
        # servo_dar is signed (sign * sqrt(|variance|)): the variances add with their signs
        v = sum(math.copysign(float(np.atleast_1d(wt[t])[j]) ** 2, float(np.atleast_1d(wt[t])[j]))
                for t in FOURIER_REST if t in wt)
        return float(math.copysign(math.sqrt(abs(v)), v))
    return float(np.atleast_1d(wt[term])[j]) if term in wt else math.nan


def _rest(p: PointBudget, m: str) -> Tuple[float, float]:
    """full - noise - dar (rho_star: linear; WFE: quadrature), SE of the full mean."""
    f = p.full.get(m)
    if f is None or any(t not in p.terms for t, _, _ in TERMS):
        return math.nan, math.nan
    if m.startswith("wfe"):
        v = float(f.mean) ** 2 - sum(np.sign(float(p.terms[t][m].mean)) * float(p.terms[t][m].mean) ** 2
                                     for t, _, _ in TERMS)
        return float(np.sign(v) * math.sqrt(abs(v))), float(f.se)
    return float(f.mean) - sum(float(p.terms[t][m].mean) for t, _, _ in TERMS), float(f.se)


def budget_table(points: Sequence[PointBudget]) -> str:
    """The budget per grid point as a Markdown table."""
    if not points:
        return "(no grid point)"
    keys = [k for k in ("condition", "airmass", "rate_hz", "delay_frames", "gain") if k in points[0].coords]
    implied = ("seeing_arcsec", "wind_mps") if "condition" in keys else ()     # they go with the condition
    extra = [k for k in points[0].coords if k not in keys and k not in implied
             and len({str(p.coords[k]) for p in points}) > 1]
    keys += extra
    head = (keys + ["seeds", "rho_star full", "noise", "dar", "rest", "WFE 730 full [nm]", "noise [nm]",
                    "dar [nm]", "Fourier noise / dar / rest / total [nm]"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for p in points:
        t = p.terms
        r_rho, _ = _rest(p, "rho_star_mean")
        f = " / ".join("-" if not np.isfinite(v) else f"{v:.1f}"
                       for v in (_f730(p, "noise"), _f730(p, "dar"), _f730(p, "rest"),
                                 p.fourier["wfe_nm"] if p.fourier else math.nan))
        row = [f"{p.coords[k]:g}" if isinstance(p.coords[k], float) else str(p.coords[k]) for k in keys]
        row += [str(len(p.seeds)), _pm(p.full["rho_star_mean"], ".2e"),
                _pm(t.get("noise", {}).get("rho_star_mean"), ".2e"), _pm(t.get("dar", {}).get("rho_star_mean"), ".2e"),
                "-" if not np.isfinite(r_rho) else f"{r_rho:.2e}",
                _pm(p.full["wfe_nm"], ".1f"), _pm(t.get("noise", {}).get("wfe_nm"), ".1f"),
                _pm(t.get("dar", {}).get("wfe_nm"), ".1f"), f]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def failures_table(ds: Any) -> str:
    """Every run that is not ok: variant, seed, point, status and reason (Markdown)."""
    names = study_variants(ds)
    status = str_values(ds["status"].values)
    reason = str_values(ds["reason"].values) if "reason" in ds else [""] * len(status)
    labels = str_values(ds["label"].values) if "label" in ds else [""] * len(status)
    seeds = np.asarray(ds["seed"].values).tolist() if "seed" in ds.coords else [""] * len(status)
    rows = [(labels[i], names[i] or "-", seeds[i], status[i], reason[i][:160].replace("|", "/"))
            for i in range(len(status)) if status[i] != rrec.STATUS_OK]
    if not rows:
        return "No run failed, diverged or is missing."
    counts: Dict[str, int] = {}
    for r in rows:
        counts[r[3]] = counts.get(r[3], 0) + 1
    lines = [", ".join(f"{v} {k}" for k, v in sorted(counts.items())) + f" of {len(status)} runs.", "",
             "| run | variant | seed | status | reason |", "|---|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} | {e} |" for a, b, c, d, e in rows[:200]]
    if len(rows) > 200:
        lines.append(f"| ... {len(rows) - 200} more | | | | |")
    return "\n".join(lines)


# --------------------------------------------------------------------------- figures
def representative_runs(ds: Any) -> List[Tuple[str, str, str]]:
    """(tag, title, run id) per loop setting (the values of :data:`LOOP_COORDS` in ``ds``) at
    its representative point: condition p50 (else the setting's first condition) and the
    airmass closest to 1.25; an ok run first. Empty for a store without runs."""
    if not ds.sizes.get("run", 0):
        return []
    ids = str_values(ds["run"].values)
    status = str_values(ds["status"].values)
    loop = [c for c in LOOP_COORDS if c in ds.coords]
    keys = [tuple(np.asarray(ds[c].values).tolist()[i] for c in loop) for i in range(len(ids))]
    cond = str_values(ds["condition"].values) if "condition" in ds.coords else [""] * len(ids)
    am = np.asarray(ds["airmass"].values, float) if "airmass" in ds.coords else np.ones(len(ids))
    out = []
    for key in sorted(set(keys), key=lambda k: tuple(float(v) for v in k)):
        idx = [i for i in range(len(ids)) if keys[i] == key]
        want = REPRESENTATIVE["condition"]
        at_c = [i for i in idx if cond[i] == want] or [i for i in idx if cond[i] == cond[idx[0]]]
        best = min(abs(am[i] - REPRESENTATIVE["airmass"]) for i in at_c)
        cand = [i for i in at_c if abs(am[i] - REPRESENTATIVE["airmass"]) == best]
        pick = next((i for i in cand if status[i] == rrec.STATUS_OK), cand[0])
        parts = [f"{c} {v:g}" if isinstance(v, float) else f"{c} {v}" for c, v in zip(loop, key)]
        where = ", ".join(x for x in (cond[pick], f"airmass {am[pick]:g}") if x)
        tag = "_".join(f"{c}{v:g}" if isinstance(v, float) else f"{c}{v}" for c, v in zip(loop, key)) or "all"
        out.append((tag.replace(".", "p"), f"{', '.join(parts) or 'every run'} ({where})", ids[pick]))
    return out


def budget_figure(points: Sequence[PointBudget]):
    """Rows: rho_star of the full model, then the noise and the dar terms (by removal, error bars:
    SE over seeds); columns: airmass; x: seeing; one colour per loop setting."""
    import matplotlib  # local: selects the Agg backend, and only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: selects the Agg backend, and only when a figure is drawn

    air = sorted({float(p.coords.get("airmass", math.nan)) for p in points})
    loop_keys = [k for k in ("rate_hz", "delay_frames", "gain") if len({p.coords.get(k) for p in points}) > 1]
    loops = sorted({tuple(p.coords.get(k) for k in loop_keys) for p in points})
    colors = _colors(len(loops))
    rows = [("full", "rho_star, full model"), ("noise", "noise term (full - no noise)"),
            ("dar", "DAR term (full - no chromatic shift)")]
    fig, axes = plt.subplots(len(rows), len(air), figsize=(4.2 * len(air), 3.0 * len(rows)), squeeze=False,
                             sharex=True, sharey="row")
    for c, a in enumerate(air):
        for r, (what, title) in enumerate(rows):
            ax = axes[r][c]
            for col, lv in zip(colors, loops):
                ps = sorted((p for p in points if float(p.coords.get("airmass", math.nan)) == a
                             and tuple(p.coords.get(k) for k in loop_keys) == lv),
                            key=lambda p: float(p.coords.get("seeing_arcsec", 0.0)))
                xs, ys, es = [], [], []
                for p in ps:
                    s = p.full["rho_star_mean"] if what == "full" else p.terms.get(what, {}).get("rho_star_mean")
                    xs.append(float(p.coords.get("seeing_arcsec", math.nan)))
                    ys.append(float(s.mean) if s is not None else math.nan)
                    es.append(float(s.se) if s is not None and np.isfinite(s.se) else 0.0)
                ax.errorbar(xs, ys, yerr=es, color=col, marker="o", ms=3, lw=1.2, capsize=2,
                            label=describe_key(loop_keys, lv))
            if what == "full":
                ax.axhline(rrec.RHO_STAR_REQUIREMENT, color="k", ls="--", lw=1, label="requirement 1e-4")
            else:
                ax.axhline(0.0, color="0.5", lw=0.8)
            ax.set_title(f"{title}\nairmass {a:g}", fontsize=9)
            if r == len(rows) - 1:
                ax.set_xlabel("seeing at zenith, 500 nm [arcsec]")
            if c == 0:
                ax.set_ylabel("rho_star, outer mean [fraction]")
            ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    axes[0][0].legend(fontsize=7)
    fig.suptitle("rho_star and its noise and DAR terms per grid point (mean ± SE over seeds, paired by seed)")
    fig.tight_layout()
    return fig


def fourier_terms_figure(points: Sequence[PointBudget]):
    """e2e term (WFE at 730 nm, quadrature by removal, SE error bars) against the Fourier model's
    term at the same configuration: noise, dar, rest, and the total."""
    import matplotlib  # local: selects the Agg backend, and only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: selects the Agg backend, and only when a figure is drawn

    panels = ("noise", "dar", "rest", "total")
    fig, axes = plt.subplots(1, len(panels), figsize=(4.0 * len(panels), 3.8), squeeze=False)
    for ax, term in zip(axes[0], panels):
        xs, ys, es = [], [], []
        for p in points:
            if term == "total":
                s = p.full["wfe_nm"]
                y, e = (float(s.mean), float(s.se)) if s is not None else (math.nan, math.nan)
                x = float(p.fourier["wfe_nm"]) if p.fourier else math.nan
            elif term == "rest":
                y, e = _rest(p, "wfe_nm")
                x = _f730(p, "rest")
            else:
                s = p.terms.get(term, {}).get("wfe_nm")
                y, e = (float(s.mean), float(s.se)) if s is not None else (math.nan, math.nan)
                x = _f730(p, term)
            xs.append(x), ys.append(y), es.append(e if np.isfinite(e) else 0.0)
        xs_a, ys_a = np.asarray(xs), np.asarray(ys)
        ok = np.isfinite(xs_a) & np.isfinite(ys_a)
        ax.set_title(f"{term}: e2e vs Fourier (730 nm)", fontsize=9)
        ax.set_xlabel("Fourier model [nm RMS]")
        ax.set_ylabel("end-to-end, by removal [nm RMS]")
        if not ok.any():
            ax.text(0.5, 0.5, "no pair", transform=ax.transAxes, ha="center")
            continue
        ax.errorbar(xs_a[ok], ys_a[ok], yerr=np.asarray(es)[ok], fmt="o", ms=3, capsize=2, alpha=0.8)
        lo = float(min(0.0, xs_a[ok].min(), ys_a[ok].min()))
        hi = float(max(xs_a[ok].max(), ys_a[ok].max())) * 1.05 + 1e-9
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8, label="1:1")
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.nanmedian(ys_a[ok] / xs_a[ok]) if np.all(xs_a[ok] != 0) else math.nan
        ax.legend(fontsize=7, title=f"median e2e/Fourier {ratio:.3g}", title_fontsize=7)
    fig.suptitle("error terms per grid point: end-to-end (by removal) against the Fourier model")
    fig.tight_layout()
    return fig


# --------------------------------------------------------------------------- the report
def study_report(ds: Any, out_dir: Any, command: str = "", fourier: bool = True, dpi: int = 110,
                 log: Callable[[str], None] = lambda s: None, store_path: str = "") -> Path:
    """Write the figure set and ``report.md`` of a study store ``ds`` into ``out_dir``."""
    import matplotlib  # local: selects the Agg backend, and only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: selects the Agg backend, and only when a figure is drawn

    out = Path(out_dir)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    names = study_variants(ds)
    status = str_values(ds["status"].values)
    full_idx = [i for i, v in enumerate(names) if v == "full"]
    shift_idx = [i for i, v in enumerate(names) if v in ("full", "no_dar")]
    points = point_budgets(ds)
    if fourier:
        add_fourier(points, log)
    made: Dict[str, str] = {}

    def save(name: str, make: Callable[[], Any]) -> None:
        try:
            fig = make()
        except F.FigureSkipped as exc:
            made[name] = f"skipped: {exc}"
            return
        path = out / "figures" / f"{name}.png"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        made[name] = str(path.relative_to(out))

    sub_shift = ds.isel(run=shift_idx) if shift_idx else ds.isel(run=full_idx)
    shift_c = _coord("atmosphere.chromatic_shift")   # a store of another grid may not vary it
    save("rho_star_vs_seeing", lambda: F.rho_star_vs_seeing(sub_shift, linestyle_by=shift_c if shift_c in ds.coords else None))
    save("budget_per_point", lambda: budget_figure(points))
    if fourier:
        save("e2e_vs_fourier_terms", lambda: fourier_terms_figure(points))
    sub_full = ds.isel(run=full_idx)
    save("integration_time_map", lambda: F.integration_time_map(sub_full))
    if fourier:
        save("e2e_vs_fourier", lambda: F.e2e_vs_fourier(sub_full))
    lwe_modes = sorted(set(str_values(sub_full["lwe"].values))) if "lwe" in sub_full.coords else []
    lwe_text = ""
    if len(lwe_modes) > 1:            # `ristretto-grid study lwe=disabled,petal,cooling`: the LWE comparison

        save("lwe", lambda: L.lwe_figure(sub_full))
        lwe_text = L.lwe_table(sub_full)
    lwe_extra: Dict[str, str] = {}    # the LWE scan / B-WFS types of a study run on those grids
    if sub_full.sizes.get("run", 0) and LS.is_sensors(sub_full):
        save("lwe_sensors", lambda: LS.sensor_figure(sub_full))
        lwe_extra["lwe_sensors"] = LS.sensor_tables(sub_full)
    elif sub_full.sizes.get("run", 0) and S.is_scan(sub_full):
        save("lwe_scan", lambda: S.scan_figure(sub_full))
        lwe_extra["lwe_scan"] = S.scan_table(sub_full)
    point_made = []                   # the focal-plane and PSD figures of each loop setting
    frame = F.runs_frame(sub_full) if sub_full.sizes.get("run", 0) else None
    for tag, title, run in representative_runs(sub_full):
        row = []
        for fig_name, _ in POINT_FIGURES:
            name = f"{fig_name}_{tag}"
            maker = getattr(F, fig_name)
            try:
                save(name, lambda: maker(sub_full, run, frame))
            except (KeyError, ValueError, IndexError) as exc:      # an old store's partial variables
                made[name] = f"skipped: cannot be drawn from this store ({type(exc).__name__}: {exc})"
            row.append((fig_name, name))
        point_made.append((title, run, row))
    seeds = sorted({int(s) for s in np.asarray(ds["seed"].values).tolist()}) if "seed" in ds.coords else []
    fid = sorted(set(str_values(ds["fidelity"].values))) if "fidelity" in ds.coords else ["?"]
    counts: Dict[str, int] = {}
    for s in status:
        counts[s] = counts.get(s, 0) + 1
    text = [f"# Study report: {Path(store_path).name or 'store'}",
            "",
            f"Written {_dt.datetime.now(_dt.timezone.utc).strftime('%Y-%m-%d %H:%M UTC')}"
            + (f" by `{command}`" if command else "") + ".",
            f"{ds.sizes['run']} runs ({', '.join(f'{v} {k}' for k, v in sorted(counts.items()))}); "
            f"{len(points)} grid points; variants {', '.join(sorted({v for v in names if v}))}; seeds {seeds}; "
            f"fidelity {', '.join(fid)}.",
            "",
            "Every number is the mean ± standard error over the seeds of a grid point. The noise and DAR "
            "terms are attributed by removal, paired by seed (full - variant: linear for rho_star, in "
            "quadrature for the WFE); `rest` = full - noise - dar (servo lag, sensor, chromatism, fitting, "
            "PIAAN leak). The terms interact, so `rest` is what is left, not a measured term "
            "(`ristretto-grid budget` splits it at one configuration).",
            ""]
    sections = [("rho_star against the seeing", "rho_star_vs_seeing",
                 "Solid: full model; dashed: without the chromatic pupil shift (science on the WFS footprint); "
                 "error bars: standard error over the seeds."),
                ("Budget per grid point", "budget_per_point", None),
                ("End-to-end against the Fourier model, per term", "e2e_vs_fourier_terms",
                 "WFE at 730 nm from the long-exposure Strehl (Marechal); Fourier terms at 730 nm, `rest` their "
                 "fitting, aliasing, servo-lag, chromatism and servo x DAR terms in quadrature."),
                ("End-to-end against the Fourier model (full runs)", "e2e_vs_fourier", None),
                ("Relative integration time (full runs)", "integration_time_map", None),
                ("Low-wind effect (full runs)", "lwe",
                 "rho_star with and without the low-wind effect per grid point (colour: LWE mode; marker: "
                 "B-WFS; `no atmosphere`: the LWE alone), mean ± SE over the seeds."),
                ("Low-wind-effect scan (full runs)", "lwe_scan",
                 "rho_star against the LWE step amplitude per cooling width (solid), with the HODM's fitting "
                 "floor of the same runs (dashed), mean ± SE over the seeds."),
                ("B-WFS types under the low-wind effect (full runs)", "lwe_sensors",
                 "rho_star of the ok runs and the diverged runs per B-WFS type and hand-over gate; a divergence "
                 "before the hand-over is the R-WFS's alone.")]
    for title, name, caption in sections:
        if name not in made:
            continue
        text += [f"## {title}", ""]
        if made[name].startswith("skipped"):
            text += [f"({made[name]})", ""]
        else:
            text += [f"![{name}]({made[name]})", ""]
        if caption:
            text += [caption, ""]
        if name == "budget_per_point":
            text += [budget_table(points), ""]
        if name == "lwe" and lwe_text:
            text += [lwe_text, ""]
        if name in lwe_extra:
            text += [lwe_extra[name], ""]
    if point_made:
        text += ["## Focal plane, contrast and PSDs per loop setting (full runs)", "",
                 f"At each loop setting's representative point ({REPRESENTATIVE['condition']}, airmass closest to "
                 f"{REPRESENTATIVE['airmass']:g}), mean over its ok seeds; `ristretto-grid plot STORE --run RUN` draws "
                 "them for any run.", ""]
        for title, run, row in point_made:
            text += [f"### {title}", "", f"Run `{run}`.", ""]
            for fig_name, name in row:
                caption = dict(POINT_FIGURES)[fig_name]
                if made[name].startswith("skipped"):
                    text += [f"- {fig_name}: {made[name]}"]
                else:
                    text += [f"![{fig_name}]({made[name]})", "", f"{fig_name}: {caption}.", ""]
            text += [""]
    text += ["## Failures", "", failures_table(ds), ""]
    (out / "report.md").write_text("\n".join(text))
    summary = [{"coords": {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in p.coords.items()},
                "seeds": p.seeds,
                "rho_star_full": _js(p.full["rho_star_mean"]),
                "terms": {t: {m: _js(s) for m, s in d.items()} for t, d in p.terms.items()},
                "fourier_730_nm": ({t: _f730(p, t) for t in ("noise", "dar", "rest")} if p.fourier else None)}
               for p in points]
    (out / "study.json").write_text(json.dumps(summary, indent=1, default=float))
    return out


def _js(s: Any) -> Optional[Dict[str, float]]:
    if s is None:
        return None
    return {"mean": float(s.mean), "se": float(s.se), "n": int(s.n)}
