"""Error budget of one configuration from its ablation set (``ristretto-grid budget``).

The ablation set is ``conf/grid/budget.yaml``: the configuration itself (``full``) and one
variant per switch of the end-to-end model (README "Error budget"), each over the same seeds.
A term's contribution is attributed **by removal**: ``full - variant`` with only that term
switched off, paired seed by seed (same phase screens and noise streams), as mean and standard
error over the seeds. For rho_star the differences are linear (coupled powers add, to first
order); for the residual WFE they are in quadrature, ``sign(d) sqrt(|full^2 - variant^2|)``.

Terms interact (the servo lag and the noise share the loop gain; an ideal sensor also removes
the optical-gain loss that amplifies noise; the B-WFS noise enters modes the R-WFS would
otherwise sense), so the parts need not sum to ``full - floor``: the budget prints the sum of
the parts and the total beside each other, and the ``floor`` variant (all switches off: ideal
noiseless sensor, no lag, no DAR, no chromatism) is what the DM and the modal basis leave
(fitting and the PIAAN's own leak).

Beside it, the Fourier model's terms of the same configuration (``fourier/``, its
``wfe_term_nm``): fitting, aliasing, servo_lag, noise, dar, chromatism.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence
import copy

import numpy as np

from ..config import flatten, to_plain
from ..fourier.modal import e2e_in_mode_bins, mode_bin_edges, model_in_mode_bins
from ..grid.expand import coord_name
from ..simulate import simulate

#: The switches of the ablation set and the value of each in every variant (conf/grid/budget.yaml).
KEYS = ("noise.rwfs", "noise.bwfs", "atmosphere.chromatic_shift", "atmosphere.index_chromatism",
        "ablation.ideal_sensor", "ablation.ideal_sensor_noise", "ablation.lag_free")
_FULL = dict(zip(KEYS, (True, True, True, True, False, False, False)))
VARIANTS: Dict[str, Dict[str, bool]] = {
    "full": dict(_FULL),
    "no_noise_rwfs": {**_FULL, "noise.rwfs": False},
    "no_noise_bwfs": {**_FULL, "noise.bwfs": False},
    "no_noise": {**_FULL, "noise.rwfs": False, "noise.bwfs": False},
    "no_dar": {**_FULL, "atmosphere.chromatic_shift": False},
    "no_chromatism": {**_FULL, "atmosphere.index_chromatism": False},
    "ideal_sensor": {**_FULL, "ablation.ideal_sensor": True, "ablation.ideal_sensor_noise": True},
    "ideal_sensor_no_noise": {**_FULL, "noise.rwfs": False, "noise.bwfs": False, "ablation.ideal_sensor": True},
    "lag_free": {**_FULL, "ablation.lag_free": True},
    "floor": {"noise.rwfs": False, "noise.bwfs": False, "atmosphere.chromatic_shift": False,
              "atmosphere.index_chromatism": False, "ablation.ideal_sensor": True,
              "ablation.ideal_sensor_noise": False, "ablation.lag_free": True},
}
#: (term, the variant that removes it, what it is)
TERMS = (
    ("noise_rwfs", "no_noise_rwfs", "photon + excess + read noise of the R-WFS"),
    ("noise_bwfs", "no_noise_bwfs", "photon + excess + read noise of the B-WFS"),
    ("noise", "no_noise", "noise of both sensors"),
    ("dar", "no_dar", "chromatic pupil shift between sensing and science (DAR footprints)"),
    ("chromatism", "no_chromatism", "science-band chromatism of the air index"),
    ("sensor", "ideal_sensor", "WFS non-linearity, optical gain, aliasing (ideal sensor with the same noise)"),
    ("servo_lag", "lag_free", "loop delay (lag-free loop)"),
)
#: The Fourier model's term closest to each e2e term.
FOURIER_TERM = {"noise": "noise", "dar": "dar", "chromatism": "chromatism", "sensor": "aliasing",
                "servo_lag": "servo_lag", "floor": "fitting"}


def _truth(v: Any) -> Optional[bool]:
    s = str(v).strip().lower()
    return True if s in ("true", "1", "1.0") else False if s in ("false", "0", "0.0") else None


def variant_names(ds: Any) -> List[Optional[str]]:
    """The budget variant of every run of ``ds`` (None: not one of VARIANTS)."""
    n = ds.sizes["run"]
    cols = {}
    for k in KEYS:
        c = coord_name(k)
        cols[k] = [_truth(v) for v in np.asarray(ds[c].values).tolist()] if c in ds.coords else [_FULL[k]] * n
    out: List[Optional[str]] = []
    for i in range(n):
        got = {k: cols[k][i] for k in KEYS}
        out.append(next((name for name, v in VARIANTS.items() if v == got), None))
    return out


def variant_names_of_config(config: Dict[str, Any]) -> Optional[str]:
    """The budget variant of a plain run config (None: not one of VARIANTS)."""
    flat = flatten(config)
    got = {k: bool(flat[k]) for k in KEYS}
    return next((name for name, v in VARIANTS.items() if v == got), None)


@dataclass
class Stat:
    mean: Any
    se: Any
    n: int


def _stat(a: np.ndarray) -> Stat:
    a = np.asarray(a, dtype=float)
    n = a.shape[0]
    m = a.mean(axis=0) if n else np.nan
    se = a.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.full_like(np.asarray(m, dtype=float), np.nan)
    return Stat(m, se, n)


@dataclass
class Budget:
    """Per variant and per term: rho_star per wavelength (outer fibers), per outer fiber (mean
    over wavelengths), rho_star_mean, ``wfe_nm`` (at 730 nm, from the Strehl), wfe_low_order_nm;
    mean and standard error."""

    wavelengths_m: np.ndarray
    seeds: List[int]
    variants: Dict[str, Dict[str, Stat]] = field(default_factory=dict)
    terms: Dict[str, Dict[str, Stat]] = field(default_factory=dict)
    missing: List[str] = field(default_factory=list)
    fourier: Optional[Dict[str, Any]] = None
    metrics: List[str] = field(default_factory=list)
    mode_bins: List[tuple] = field(default_factory=list)

    def sum_of_parts(self, metric: str = "rho_star_mean") -> float:
        return float(sum(self.terms[t][metric].mean for t in ("noise", "dar", "chromatism", "sensor", "servo_lag")
                         if t in self.terms))


_METRICS = ("rho_star_wl", "rho_star_fiber", "rho_star_mean", "wfe_nm", "wfe_low_order_nm", "mode_bins_nm2")
#: First KL mode of each bin of the per-mode comparison with the Fourier model (fourier/modal.py).
MODE_BIN_EDGES = (1, 11, 31, 101, 401)
#: The Fourier terms that live inside the controlled modes, at the R-WFS row of the e2e's
#: ``mode_residual_var`` (no DAR or chromatism relative to the sensor there; fitting is outside).
MODAL_FOURIER_TERMS = ("aliasing", "servo_lag", "noise")


def mode_bins(n_modes: int) -> List[tuple]:
    return mode_bin_edges(int(n_modes), MODE_BIN_EDGES)


def _per_run(ds: Any, i: int) -> Dict[str, np.ndarray]:
    rs = np.asarray(ds["rho_star"].isel(run=i).values, dtype=float)          # (fiber, wavelength)
    wl = np.asarray(ds["wavelength"].values, dtype=float)
    j = int(np.argmin(np.abs(wl - 730e-9)))
    s730 = float(np.asarray(ds["strehl"].isel(run=i).values, dtype=float)[j])
    # the science-band residual at 730 nm from its long-exposure Marechal Strehl (includes the DAR
    # and chromatism terms, which the record's wfe_nm, taken at the R-WFS row, does not see)
    wfe730 = math.sqrt(max(-math.log(s730), 0.0)) * wl[j] / (2 * math.pi) * 1e9 if s730 > 0 else np.nan
    out = {"rho_star_wl": rs[1:].mean(axis=0), "rho_star_fiber": rs[1:].mean(axis=1),
           "rho_star_mean": np.array(float(ds["rho_star_mean"].isel(run=i))),
           "wfe_nm": np.array(wfe730),
           "wfe_low_order_nm": np.array(float(ds["wfe_low_order_nm"].isel(run=i)))}
    if "mode_residual_var" in ds:
        mv = np.asarray(ds["mode_residual_var"].isel(run=i).values, dtype=float)   # nm^2, R-WFS row
        mv = mv[np.isfinite(mv)]
        out["mode_bins_nm2"] = e2e_in_mode_bins(mv, mode_bins(mv.size)) if mv.size else np.full(1, np.nan)
    return out


def budget(ds: Any) -> Budget:
    """The budget of a store holding one configuration's ablation set (ok runs only)."""
    names = variant_names(ds)
    status = [str(s) for s in np.asarray(ds["status"].values).tolist()]
    seeds_all = [int(s) for s in np.asarray(ds["seed"].values).tolist()] if "seed" in ds.coords else [0] * len(names)
    per: Dict[str, Dict[int, Dict[str, np.ndarray]]] = {}
    for i, (v, st, sd) in enumerate(zip(names, status, seeds_all)):
        if v is not None and st == "ok":
            per.setdefault(v, {})[sd] = _per_run(ds, i)
    b = Budget(wavelengths_m=np.asarray(ds["wavelength"].values, dtype=float),
               seeds=sorted(per.get("full", {})), missing=[v for v in VARIANTS if v not in per])
    metrics = [m for m in _METRICS if all(m in r for runs in per.values() for r in runs.values())]
    b.metrics = metrics
    n_modes = {int(ds.sizes.get("mode", 0))}
    b.mode_bins = mode_bins(max(n_modes)) if "mode_bins_nm2" in metrics else []
    for v, runs in per.items():
        b.variants[v] = {m: _stat(np.stack([r[m] for r in runs.values()])) for m in metrics}
    full = per.get("full", {})
    for term, v, _ in TERMS:
        d = removal(full, per.get(v, {}), metrics)
        if d is not None:
            b.terms[term] = d
    return b


def removal(full: Dict[int, Dict[str, np.ndarray]], variant: Dict[int, Dict[str, np.ndarray]],
            metrics: Sequence[str]) -> Optional[Dict[str, Stat]]:
    """A term by removal, paired by seed: per metric the mean and SE over the seeds both have of
    ``full - variant`` (metrics ``wfe*`` in quadrature, ``sign(d) sqrt(|full^2 - variant^2|)``).
    ``full`` / ``variant``: seed -> metric -> value. None when no seed has both."""
    seeds = sorted(set(full) & set(variant))
    if not seeds:
        return None
    d: Dict[str, Stat] = {}
    for m in metrics:
        a = np.stack([full[s][m] for s in seeds])
        c = np.stack([variant[s][m] for s in seeds])
        if m.startswith("wfe"):
            diff = a ** 2 - c ** 2
            d[m] = _stat(np.sign(diff) * np.sqrt(np.abs(diff)))
        else:
            d[m] = _stat(a - c)
    return d


def fourier_terms(config: Any, n_modes: int = 0) -> Dict[str, Any]:
    """The Fourier model's terms of ``config``: ``wfe_term_nm`` {term: per-wavelength nm} and
    its rho_star per wavelength (outer fibers); with ``n_modes`` also ``mode_bins_nm2``, its terms
    in the KL-mode bins of :func:`mode_bins` (term -> (n_bins,) nm^2)."""
    # local: the Fourier model, a heavy import, loads only when its terms are asked for
    from ..fourier.model import TERMS as FOURIER_TERMS

    plain = to_plain(config)
    plain["model"] = "fourier"
    ds = simulate(plain)
    wt = np.asarray(ds["wfe_term_nm"].values, dtype=float)           # (term, wavelength), term order TERMS
    out = {"wfe_term_nm": {t: wt[i] for i, t in enumerate(FOURIER_TERMS)},
           "wfe_nm": float(ds["wfe_nm"]), "wfe_low_order_nm": float(ds["wfe_low_order_nm"]),
           "rho_star_wl": np.asarray(ds["rho_star"].values, dtype=float)[1:].mean(axis=0),
           "rho_star_mean": float(ds["rho_star_mean"])}
    if n_modes:
        out["mode_bins_nm2"] = fourier_mode_bins(plain, mode_bins(n_modes))
    out["removal_nm"] = fourier_removal(plain)
    return out


#: The Fourier counterpart of an e2e removal: the switch the Fourier model also honours.
FOURIER_REMOVAL = {"chromatism": "atmosphere.index_chromatism", "dar": "atmosphere.chromatic_shift"}


def fourier_removal(config: Dict[str, Any]) -> Dict[str, np.ndarray]:
    """The Fourier model's terms attributed as the e2e attributes them, by removal: per science
    wavelength ``sign(d) sqrt(|total^2 - total_without^2|)`` [nm] with the switch of
    :data:`FOURIER_REMOVAL` off. For ``dar`` that is DAR + the lag x DAR cross-term; for
    ``chromatism`` the controlled-domain term + the fitting error's (r^2 - 1) part."""
    # local: the Fourier model, a heavy import, loads only when its terms are asked for
    from ..fourier.model import FourierModel

    def total2(cfg: Dict[str, Any]) -> np.ndarray:
        res = FourierModel(cfg).evaluate()
        return sum(np.sign(v) * np.asarray(v, float) ** 2 for v in res.wfe_terms_nm.values())

    full = total2(config)
    out = {}
    for term, key in FOURIER_REMOVAL.items():
        cfg = copy.deepcopy(config)
        sect, name = key.split(".")
        cfg[sect][name] = False
        d = full - total2(cfg)
        out[term] = np.sign(d) * np.sqrt(np.abs(d))
    return out


def fourier_mode_bins(config: Dict[str, Any], bins: Sequence[tuple]) -> Dict[str, np.ndarray]:
    """The Fourier model's terms in KL-mode bins [nm^2] (:func:`ristretto_grid.fourier.modal.model_in_mode_bins`):
    term -> (n_bins,), at the first science row (the terms inside the controlled modes are
    achromatic OPD; DAR and chromatism are not, and the e2e ``mode_residual_var`` at the R-WFS row
    has neither)."""
    # local: the Fourier model, a heavy import, loads only when its terms are asked for
    from ..fourier.model import FourierModel

    model = FourierModel(config)
    res = model.evaluate()
    return {t: np.asarray(v, dtype=float)[0] * 1e18 for t, v in model_in_mode_bins(model, res, bins).items()}


def _pm(s: Optional[Stat], fmt: str, i: Optional[int] = None) -> str:
    """``mean ± se`` (``mean`` alone without an SE; ``-`` for no value)."""
    if s is None:
        return "-"
    m = s.mean if i is None else s.mean[i]
    e = s.se if i is None else s.se[i]
    if not np.isfinite(m):
        return "-"
    return f"{format(float(m), fmt)} ± {format(float(e), fmt)}" if np.isfinite(e) else format(float(m), fmt)


def budget_text(b: Budget) -> str:
    """The budget as a table (Markdown-friendly)."""
    wl = [f"{w * 1e9:.0f} nm" for w in b.wavelengths_m]
    lines = [f"Error budget by removal, {len(b.seeds)} seed(s) {b.seeds} (mean ± standard error of the paired "
             f"differences full - variant; the parts need not sum)", ""]
    if b.missing:
        lines.append(f"variants without an ok run: {', '.join(b.missing)}")
    lines.append("| term | rho_star_mean | " + " | ".join(f"rho_star {w}" for w in wl)
                 + " | WFE at 730 nm [nm] | low-order WFE at 1600 nm [nm] | Fourier term [nm, 730 nm] |")
    lines.append("|" + "---|" * (5 + len(wl)))
    i730 = int(np.argmin(np.abs(b.wavelengths_m - 730e-9)))

    def fourier(term: str) -> str:
        if not b.fourier or FOURIER_TERM.get(term) not in b.fourier["wfe_term_nm"]:
            return "-"
        text = f"{b.fourier['wfe_term_nm'][FOURIER_TERM[term]][i730]:.1f}"
        if term in b.fourier.get("removal_nm", {}):
            text += f" (by removal {b.fourier['removal_nm'][term][i730]:.1f})"
        return text

    if "full" in b.variants:
        f = b.variants["full"]
        lines.append("| **full** | " + _pm(f["rho_star_mean"], ".2e") + " | "
                     + " | ".join(_pm(f["rho_star_wl"], ".2e", i) for i in range(len(wl)))
                     + f" | {_pm(f['wfe_nm'], '.1f')} | {_pm(f['wfe_low_order_nm'], '.1f')} | "
                     + (f"{b.fourier['wfe_nm']:.1f} (total)" if b.fourier else "-") + " |")
    for term, v, what in TERMS:
        if term not in b.terms:
            continue
        d = b.terms[term]
        lines.append(f"| {term} | " + _pm(d["rho_star_mean"], ".2e") + " | "
                     + " | ".join(_pm(d["rho_star_wl"], ".2e", i) for i in range(len(wl)))
                     + f" | {_pm(d['wfe_nm'], '.1f')} | {_pm(d['wfe_low_order_nm'], '.1f')} | {fourier(term)} |")
    if "floor" in b.variants:
        f = b.variants["floor"]
        lines.append("| floor (fitting + PIAAN) | " + _pm(f["rho_star_mean"], ".2e") + " | "
                     + " | ".join(_pm(f["rho_star_wl"], ".2e", i) for i in range(len(wl)))
                     + f" | {_pm(f['wfe_nm'], '.1f')} | {_pm(f['wfe_low_order_nm'], '.1f')} | {fourier('floor')} |")
    if "full" in b.variants and "floor" in b.variants:
        tot = float(b.variants["full"]["rho_star_mean"].mean - b.variants["floor"]["rho_star_mean"].mean)
        lines += ["", f"rho_star_mean: full - floor = {tot:.2e}; sum of the parts (noise, dar, chromatism, sensor, "
                      f"servo_lag) = {b.sum_of_parts():.2e} (the difference is the interaction of the terms)"]
    if b.fourier:
        lines.append(f"Fourier model: rho_star_mean {b.fourier['rho_star_mean']:.2e}, WFE {b.fourier['wfe_nm']:.1f} nm, "
                     f"low order {b.fourier['wfe_low_order_nm']:.1f} nm")
    lines += modal_text(b)
    lines += ["", "WFE at 730 nm: from the long-exposure Strehl at 730 nm (Marechal), so it includes the DAR "
                  "and chromatism terms; the low-order WFE (within 3 cycles per pupil) is the record's, at the "
                  "R-WFS row.", "Terms: " + "; ".join(f"{t}: {w}" for t, _, w in TERMS)]
    return "\n".join(lines)


def budget_figure(b: Budget):
    """Bars of each term's rho_star contribution per science wavelength (error bars: standard
    error over the seeds), and the WFE terms beside the Fourier model's."""
    import matplotlib  # local: selects the Agg backend, and only when a figure is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # local: selects the Agg backend, and only when a figure is drawn

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4.5))
    terms = [t for t, _, _ in TERMS if t in b.terms]
    nw = len(b.wavelengths_m)
    width = 0.8 / max(nw, 1)
    x = np.arange(len(terms) + 2)
    labels = ["full"] + terms + ["floor"]
    for j in range(nw):
        vals, errs = [], []
        for name in labels:
            src = b.variants.get(name) if name in ("full", "floor") else b.terms.get(name)
            s = src["rho_star_wl"] if src else None
            vals.append(float(s.mean[j]) if s is not None else np.nan)
            errs.append(float(s.se[j]) if s is not None and np.isfinite(s.se[j]) else 0.0)
        ax.bar(x + (j - (nw - 1) / 2) * width, vals, width, yerr=errs, capsize=2,
               label=f"{b.wavelengths_m[j] * 1e9:.0f} nm")
    ax.axhline(1e-4, color="k", ls=":", lw=1, label="requirement 1e-4")
    ax.set_xticks(x, labels, rotation=35, ha="right")
    ax.set_ylabel("rho_star (outer fibers) / contribution by removal")
    ax.set_title("e2e: rho_star and each term's part")
    ax.legend(fontsize=7, ncol=2)
    e2e = [float(b.terms[t]["wfe_nm"].mean) for t in terms]
    e2e_err = [float(b.terms[t]["wfe_nm"].se) if np.isfinite(b.terms[t]["wfe_nm"].se) else 0.0 for t in terms]
    xx = np.arange(len(terms))
    bx.bar(xx - 0.2, e2e, 0.4, yerr=e2e_err, capsize=2, label="e2e (quadrature, by removal)")
    if b.fourier:
        i730 = int(np.argmin(np.abs(b.wavelengths_m - 730e-9)))
        fv = [float(b.fourier["wfe_term_nm"].get(FOURIER_TERM.get(t, ""), np.full(nw, np.nan))[i730]) for t in terms]
        bx.bar(xx + 0.2, fv, 0.4, label="Fourier model (730 nm)")
    bx.set_xticks(xx, terms, rotation=35, ha="right")
    bx.set_ylabel("residual WFE [nm RMS]")
    bx.set_title("WFE per term")
    bx.legend(fontsize=8)
    fig.tight_layout()
    return fig


def variants_table(names: Sequence[str] = tuple(VARIANTS)) -> str:
    """The ablation set as a Markdown table (README)."""
    head = "| variant | " + " | ".join(KEYS) + " |"
    rows = [head, "|" + "---|" * (len(KEYS) + 1)]
    for n in names:
        rows.append(f"| {n} | " + " | ".join(str(VARIANTS[n][k]).lower() for k in KEYS) + " |")
    return "\n".join(rows)


def modal_text(b: Budget) -> List[str]:
    """Per KL-mode bin: the e2e residual variance of the full model and its terms by removal
    (noise, sensor, servo lag; variances subtract linearly) beside the Fourier model's terms in the
    same bins (``fourier/modal.py``), nm^2; the ratio e2e / Fourier of the sum."""
    if not b.mode_bins or "full" not in b.variants or "mode_bins_nm2" not in b.variants["full"]:
        return []
    fb = (b.fourier or {}).get("mode_bins_nm2") or {}
    names = [f"{a}-{z}" for a, z in b.mode_bins]
    lines = ["", "Residual variance per KL-mode bin [nm^2] at the R-WFS row (e2e `mode_residual_var`, mean ± SE "
                 "over seeds; terms by removal) beside the Fourier model's terms in the same bins:", "",
             "| | " + " | ".join(f"modes {n}" for n in names) + " |", "|" + "---|" * (len(names) + 1)]
    f = b.variants["full"]["mode_bins_nm2"]
    lines.append("| e2e full | " + " | ".join(_pm(f, ".3g", i) for i in range(len(names))) + " |")
    for term in ("noise", "sensor", "servo_lag"):
        if term in b.terms and "mode_bins_nm2" in b.terms[term]:
            d = b.terms[term]["mode_bins_nm2"]
            lines.append(f"| e2e {term} | " + " | ".join(_pm(d, ".3g", i) for i in range(len(names))) + " |")
    if "floor" in b.variants and "mode_bins_nm2" in b.variants["floor"]:
        lines.append("| e2e floor | " + " | ".join(_pm(b.variants["floor"]["mode_bins_nm2"], ".3g", i)
                                                  for i in range(len(names))) + " |")
    if fb:
        tot = np.zeros(len(names))
        for t in MODAL_FOURIER_TERMS:
            if t in fb:
                v = np.asarray(fb[t], float)
                tot = tot + v
                lines.append(f"| Fourier {t} | " + " | ".join(f"{x:.3g}" for x in v) + " |")
        lines.append("| Fourier " + " + ".join(MODAL_FOURIER_TERMS) + " | " + " | ".join(f"{x:.3g}" for x in tot) + " |")
        ratio = np.asarray(f.mean, float) / np.where(tot > 0, tot, np.nan)
        lines.append("| e2e full / Fourier sum | " + " | ".join(f"{x:.2f}" for x in ratio) + " |")
    return lines


def loops_text(budgets: Dict[str, Budget], what: str = "") -> str:
    """Several budgets side by side (one per loop setting): rho_star and the WFE at 730 nm of the
    full model and of each term by removal (mean ± SE over the seeds), beside the Fourier model's
    total and terms; then the e2e / Fourier ratio of the residual variance per KL-mode bin."""
    names = list(budgets)
    lines = [f"Error budget per loop setting{(' at ' + what) if what else ''}: e2e by removal (mean ± SE over "
             "the seeds, paired by seed) beside the Fourier model (730 nm). rho_star is the outer-fiber mean "
             "over the science band.", "",
             "| term | " + " | ".join(names) + " |", "|" + "---|" * (len(names) + 1)]

    def cell(b: Budget, term: str, metric: str, fmt: str) -> str:
        src = b.variants.get(term) if term in ("full", "floor") else b.terms.get(term)
        return _pm(src[metric], fmt) if src and metric in src else "-"

    def fourier(b: Budget, term: str) -> str:
        if not b.fourier:
            return "-"
        if term == "full":
            return f"{b.fourier['wfe_nm']:.1f}"
        ft = FOURIER_TERM.get(term)
        if ft not in b.fourier["wfe_term_nm"]:
            return "-"
        i730 = int(np.argmin(np.abs(b.wavelengths_m - 730e-9)))
        text = f"{b.fourier['wfe_term_nm'][ft][i730]:.1f}"
        if term in b.fourier.get("removal_nm", {}):
            text += f" (by removal {b.fourier['removal_nm'][term][i730]:.1f})"
        return text

    rows = ["full"] + [t for t, _, _ in TERMS] + ["floor"]
    for term in rows:
        lines.append(f"| {term}: rho_star e2e | " + " | ".join(cell(budgets[n], term, "rho_star_mean", ".2e")
                                                          for n in names) + " |")
    lines.append("| full: rho_star Fourier | " + " | ".join(
        f"{budgets[n].fourier['rho_star_mean']:.2e}" if budgets[n].fourier else "-" for n in names) + " |")
    for term in rows:
        lines.append(f"| {term}: WFE 730 nm e2e [nm] | " + " | ".join(cell(budgets[n], term, "wfe_nm", ".1f")
                                                                 for n in names) + " |")
        if term == "full" or FOURIER_TERM.get(term):
            lab = FOURIER_TERM.get(term, "total") if term != "full" else "total"
            lines.append(f"| {term}: Fourier {lab} [nm] | " + " | ".join(fourier(budgets[n], term) for n in names) + " |")
    b0 = budgets[names[0]]
    if b0.mode_bins and all((b.fourier or {}).get("mode_bins_nm2") for b in budgets.values()):
        bins = [f"{a}-{z}" for a, z in b0.mode_bins]
        lines += ["", "e2e full / Fourier (" + " + ".join(MODAL_FOURIER_TERMS) + ") residual variance per KL-mode bin "
                  "(R-WFS row), and e2e noise term / Fourier noise:", "",
                  "| loop | " + " | ".join(f"modes {x}" for x in bins) + " | noise " + " | noise ".join(bins) + " |",
                  "|" + "---|" * (2 * len(bins) + 1)]
        for n in names:
            b = budgets[n]
            fb = b.fourier["mode_bins_nm2"]
            tot = sum(np.asarray(fb[t], float) for t in MODAL_FOURIER_TERMS if t in fb)
            full = np.asarray(b.variants["full"]["mode_bins_nm2"].mean, float) if "full" in b.variants else np.nan
            noise = (np.asarray(b.terms["noise"]["mode_bins_nm2"].mean, float)
                     if "noise" in b.terms and "mode_bins_nm2" in b.terms["noise"] else np.full(len(bins), np.nan))
            with np.errstate(divide="ignore", invalid="ignore"):
                r1 = full / tot
                r2 = noise / np.asarray(fb.get("noise", np.full(len(bins), np.nan)), float)
            lines.append(f"| {n} | " + " | ".join(f"{x:.2f}" for x in np.atleast_1d(r1)) + " | "
                         + " | ".join(f"{x:.2f}" for x in np.atleast_1d(r2)) + " |")
        ideal = [n for n in names if {"ideal_sensor", "ideal_sensor_no_noise"} <= set(budgets[n].variants)
                 and "mode_bins_nm2" in budgets[n].variants["ideal_sensor"]]
        if ideal:
            lines += ["", "Noise of the ideal sensor (ideal_sensor - ideal_sensor_no_noise: the real sensor's per-mode "
                      "noise variance calibrated on a flat wavefront, optical gain 1, no non-linearity) / Fourier noise, "
                      "per KL-mode bin:", "", "| loop | " + " | ".join(f"modes {x}" for x in bins) + " |",
                      "|" + "---|" * (len(bins) + 1)]
            for n in ideal:
                b = budgets[n]
                v = (np.asarray(b.variants["ideal_sensor"]["mode_bins_nm2"].mean, float)
                     - np.asarray(b.variants["ideal_sensor_no_noise"]["mode_bins_nm2"].mean, float))
                with np.errstate(divide="ignore", invalid="ignore"):
                    r = v / np.asarray(b.fourier["mode_bins_nm2"]["noise"], float)
                lines.append(f"| {n} | " + " | ".join(f"{x:.2f}" for x in np.atleast_1d(r)) + " |")
    return "\n".join(lines)
