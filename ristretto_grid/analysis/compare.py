"""Comparison of a results store with a baseline store: the nightly regression check.

Runs are matched by their identity (``run``, the hash of the resolved physics config,
:func:`ristretto_grid.config.run_id`), or with ``match="label"`` by their grid point (the
axis overrides, seed included) when a deliberate config change renamed every run.

For every matched pair:

* a **status change** (``ok -> diverged``, ``diverged -> ok``, ``ok -> failed`` ...) is a
  regression: a case that must stay diverged is a case too;
* when both are ``ok``, every compared variable (tolerance file, ``conf/compare.yaml``) is
  compared element by element: it passes when ``|new - base| <= max(abs, rel * |base|)``;
  NaN on both sides is equal, on one side only a change.  Timing (``wall_s``,
  ``ms_per_frame`` ...) is never compared.

A run of the baseline that the new store lacks (or has not finished) is **missing**, a
regression; a run only in the new store is **new** (reported, not a regression).  Missing
and new runs with the same grid point are reported as "identity changed" with the config
keys that differ.

**Sanity** (every ok run of the new store, whatever the baseline): an element that is
infinite, outside the variable's physical bounds (``bounds`` of the tolerance file:
couplings and Strehl in [0, 1], WFE and variances >= 0), or NaN where another ok run or the
matched baseline run is finite, or NaN where another seed of the same config is finite (a
structural NaN, such as the central fiber's planet coupling, is NaN in every run of the
config) is a regression.  The baseline's invalid values are noted.

**Seed ensembles**: runs that differ only by their seed (same config otherwise), at least
``ensemble.min_seeds`` of them ok in both stores.  Each run enters them with one number per
variable (per-fiber variables: the mean of the outer fibers and wavelengths; per-wavelength
ones: the band mean).  Their members' element-by-element differences are reported but do
not regress (a closed loop amplifies rounding differences: single fibers move beyond
tolerance between machines).  Two tests regress:

* **seed by seed** (``ensemble.paired``, on by default): each member's run number against
  the same seed's in the baseline (runs are matched by identity, the seed is part of it),
  with the variable's tolerance.  The seed fixes the turbulence, so a member's number is
  compared with its own realisation, not with its ensemble's scatter, and a single bad seed
  (NaN, -1, x1000, x1.5) cannot hide in the standard error it inflates.  On an unchanged
  rerun on another machine the largest run-number difference is 0.75 of the tolerance
  (rho_star; results/baselines/nightly.zarr against a rerun); a deliberate change of the
  random stream moves every seed and needs ``ensemble: {paired: false}`` and a bless.
* **the ensemble mean**, when ``|mean_new - mean_base|`` exceeds both ``n_sigma`` combined
  standard errors ``sqrt(se_new^2 + se_base^2)`` (se = sample standard deviation / sqrt(n))
  and the variable's tolerance: a shift of the whole ensemble.  With few seeds the standard
  error is itself uncertain (Student t with ~2n-2 degrees of freedom): use >= 5 seeds or
  raise ``n_sigma``.

``exact=True`` (determinism check on one machine) also regresses on any difference at all,
within tolerance or not.
"""
from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Tuple
import warnings

import numpy as np
import xarray as xr

from .. import record as rrec
from ..config import ConfigError
from .matching import MATCHES, Ensembles, _ensemble_label, _Side, match_runs, seed_ensembles
from .report import figure, markdown, write_report
from .results import (Comparison, Deviation, EnsembleChange, InvalidValue, RunRef, SeedChange, StatusChange,
                      VarChange, _fmt, _pct, _rel)
from ..tolerances import Tolerance, Tolerances, default_tolerances_path, invalid_values
from .tables import outer_fibers

__all__ = ["MATCHES", "Comparison", "Deviation", "EnsembleChange", "InvalidValue", "RunRef", "SeedChange",
           "StatusChange", "Tolerance", "Tolerances", "VarChange", "invalid_values", "compare_stores", "default_tolerances_path", "figure", "markdown",
           "write_report"]


def _element_names(ds: xr.Dataset, name: str, flat_index: int) -> str:
    dims = ds[name].dims[1:]
    if not dims:
        return ""
    shape = ds[name].shape[1:]
    idx = np.unravel_index(flat_index, shape)
    parts = []
    for d, k in zip(dims, idx):
        if d == "wavelength" and "wavelength" in ds.coords:
            parts.append(f"{1e9 * float(ds['wavelength'].values[k]):.0f} nm")
        elif d in ds.coords and ds[d].ndim == 1:
            parts.append(f"{d}={ds[d].values[k]}")
        else:
            parts.append(f"{d}={k}")
    return "[" + ", ".join(parts) + "]"


def _diff(a: np.ndarray, b: np.ndarray, tol: Tolerance) -> Tuple[bool, np.ndarray, np.ndarray]:
    """(bit-identical, ratio |a-b|/limit per element (inf where NaN on one side), limit)."""
    identical = a.shape == b.shape and bool(np.array_equal(a, b, equal_nan=True))
    limit = tol.limit(b)
    with np.errstate(invalid="ignore", divide="ignore"):
        d = np.abs(a - b)
        ratio = np.where(limit > 0, d / np.where(limit > 0, limit, 1.0), np.where(d > 0, np.inf, 0.0))
    nan_a, nan_b = np.isnan(a), np.isnan(b)
    ratio = np.where(nan_a & nan_b, 0.0, ratio)
    ratio = np.where(nan_a ^ nan_b, np.inf, ratio)
    return identical, ratio, limit


# --------------------------------------------------------------------------- comparison
def compare_stores(new: Any, baseline: Any, tolerances: Optional[Tolerances] = None,
                   match: str = "run_id", exact: bool = False) -> Comparison:
    """Compare the store ``new`` with the store ``baseline`` (paths); see the module docstring."""
    if match not in MATCHES:
        raise ConfigError(f"match must be one of {', '.join(MATCHES)}, not {match!r}")
    tol = tolerances or Tolerances.load()
    N, B = _Side.open(new), _Side.open(baseline)
    cmp = Comparison(str(new), str(baseline), match, tol, exact=exact)
    cmp.info = {"new": N.facts(), "base": B.facts()}
    _compared_variables(cmp, N, B, tol)
    match_runs(cmp, N, B, match)
    _sanity(cmp, N, B, tol)
    ens = seed_ensembles(cmp, N, B, match, tol.min_seeds)
    _compare_pairs(cmp, N, B, tol, ens.members)
    _compare_ensembles(cmp, N, B, tol, ens)
    return cmp


def _compared_variables(cmp: Comparison, N: _Side, B: _Side, tol: Tolerances) -> None:
    """Structure: same wavelengths; which variables are compared (``cmp.compared``) or not."""
    wn = np.asarray(N.ds["wavelength"].values, float)
    wb = np.asarray(B.ds["wavelength"].values, float)
    same_wl = wn.shape == wb.shape and np.allclose(wn, wb, rtol=1e-9)
    if not same_wl:
        cmp.store_problems.append(f"science wavelengths differ: new {(wn * 1e9).round(1).tolist()} nm, "
                                  f"baseline {(wb * 1e9).round(1).tolist()} nm")
    for name, t in tol.variables.items():
        in_n, in_b = name in N.ds.data_vars, name in B.ds.data_vars
        if in_n and in_b:
            if N.ds[name].dims != B.ds[name].dims or N.ds[name].shape[1:] != B.ds[name].shape[1:]:
                cmp.store_problems.append(f"variable {name} changed shape: new {dict(N.ds[name].sizes)}, "
                                          f"baseline {dict(B.ds[name].sizes)}")
            elif "wavelength" in N.ds[name].dims and not same_wl:
                pass
            else:
                cmp.compared.append(name)
        elif in_b:
            cmp.store_problems.append(f"variable {name} is in the baseline but not in the new store")
        elif in_n:
            cmp.notes.append(f"variable {name} is new (not in the baseline): not compared")
    skip = set(tol.never) | set(tol.variables) | {"status", "reason"}
    cmp.not_compared = sorted(n for n in set(N.ds.data_vars) & set(B.ds.data_vars)
                              if n not in skip and N.ds[n].dims[:1] == ("run",))


def _sanity(cmp: Comparison, N: _Side, B: _Side, tol: Tolerances) -> None:
    """``cmp.invalid``: impossible values in the ok runs of the new store (regressions) and of the
    baseline (notes).  A NaN counts where another seed of the same config or the matched run of
    the other store is finite."""
    pos_n = {r: i for i, r in enumerate(N.ids)}
    pos_b = {r: j for j, r in enumerate(B.ids)}
    pairs = [(pos_n[rn], pos_b[rb]) for rn, rb in cmp.matched]
    for side, other, baseline in ((N, B, False), (B, N, True)):
        ok = np.asarray([str(s) == rrec.STATUS_OK for s in side.status])
        ref: Dict[str, np.ndarray] = {}
        for name in set(tol.bounds) | set(cmp.compared):
            if name in side.ds.data_vars and name in other.ds.data_vars and \
                    side.ds[name].shape[1:] == other.ds[name].shape[1:] and side.ds[name].dims[:1] == ("run",):
                r = np.full(side.ds[name].shape, np.nan)
                for i, j in pairs:
                    a, b = (i, j) if not baseline else (j, i)
                    if str(other.status[b]) == rrec.STATUS_OK:
                        r[a] = other.values(name)[b]
                ref[name] = r
        groups = [side.ensemble_key(i, cmp.match) for i in range(len(side.ids))]
        for i, name, k, x, why, n_bad, n_el in invalid_values(side.ds, ok, tol, cmp.compared, ref, side.values,
                                                              groups):
            el = _element_names(side.ds, name, k)
            cmp.invalid.append(InvalidValue(side.ids[i], side.labels[i], name, el, x, why, n_bad, n_el, baseline))


def _compare_pairs(cmp: Comparison, N: _Side, B: _Side, tol: Tolerances, member: set) -> None:
    """Every matched pair: status changes, then (both ok) every compared variable element by element."""
    pos_n = {r: i for i, r in enumerate(N.ids)}
    pos_b = {r: i for i, r in enumerate(B.ids)}
    worst: Dict[str, Deviation] = {}
    for rn, rb in cmp.matched:
        i, j = pos_n[rn], pos_b[rb]
        sn, sb = str(N.status[i]), str(B.status[j])
        if sn != sb:
            cmp.status_changes.append(StatusChange(N.ref(i), B.ref(j)))
            continue
        if sn != rrec.STATUS_OK:
            if N.reason[i] != B.reason[j]:
                cmp.notes.append(f"{rn} ({N.labels[i]}): still {sn}, reason now {N.reason[i][:120]!r} "
                                 f"(was {B.reason[j][:120]!r})")
            (cmp.identical if N.reason[i] == B.reason[j] else cmp.within).append(rn)
            continue
        all_identical, beyond = True, False
        for name in cmp.compared:
            a, b = N.values(name)[i], B.values(name)[j]
            identical, ratio, limit = _diff(np.asarray(a, float), np.asarray(b, float), tol.variables[name])
            cmp.ratios.setdefault(name, {})[rn] = 0.0 if identical else float(np.max(ratio, initial=0.0))
            if identical:
                continue
            all_identical = False
            flat = np.asarray(ratio).ravel()
            k = int(np.argmax(flat)) if flat.size else 0
            av, bv, lv = (float(np.asarray(x).ravel()[k]) for x in (a, b, limit))
            el = _element_names(N.ds, name, k)
            dev = worst.get(name)
            n_differ = (dev.n_runs_differ if dev else 0) + 1
            if dev is None or flat[k] > dev.ratio:
                worst[name] = Deviation(name, rn, N.labels[i], el, bv, av, float(flat[k]), n_differ)
            else:
                dev.n_runs_differ = n_differ
            n_bad = int(np.sum(flat > 1.0))
            if n_bad:
                beyond = True
                cmp.changes.append(VarChange(rn, N.labels[i], name, el, bv, av, lv, n_bad, int(flat.size),
                                             regressed=rn not in member))
        if all_identical:
            cmp.identical.append(rn)
        elif not beyond:
            cmp.within.append(rn)
    cmp.deviations = [worst[n] for n in cmp.compared if n in worst]


def _compare_ensembles(cmp: Comparison, N: _Side, B: _Side, tol: Tolerances, ens: Ensembles) -> None:
    """Seed-ensemble means (one number per run and variable: few tests, few false alarms)."""
    ensembles, ens_n, ens_b = ens.keys, ens.new, ens.base
    cmp.n_ensembles = len(ensembles)
    pos_n = {r: i for i, r in enumerate(N.ids)}
    pos_b = {r: j for j, r in enumerate(B.ids)}
    pair = {pos_n[rn]: pos_b[rb] for rn, rb in cmp.matched}
    for key in sorted(ensembles):
        idx_n, idx_b = ens_n[key], ens_b[key]
        label = _ensemble_label(N.labels[idx_n[0]])
        if tol.paired:
            _compare_seeds(cmp, N, B, tol, label, [(i, pair[i]) for i in idx_n
                                                   if str(B.status[pair[i]]) == rrec.STATUS_OK])
        for name in cmp.compared:
            vn = np.array([_run_scalar(N.ds, name, N.values(name)[i]) for i in idx_n])
            vb = np.array([_run_scalar(B.ds, name, B.values(name)[j]) for j in idx_b])
            (mn, se_n), (mb, se_b) = _mean_se(vn), _mean_se(vb)
            if mn == mb or (math.isnan(mn) and math.isnan(mb)):
                continue
            d = abs(mn - mb)
            se = math.sqrt(se_n ** 2 + se_b ** 2)
            limit = float(tol.variables[name].limit(np.asarray(mb)))
            regressed = bool((d > tol.n_sigma * se and d > limit) or (math.isnan(mn) != math.isnan(mb)))
            cmp.ensembles.append(EnsembleChange(key, label, name, _scalar_what(N.ds, name), len(idx_n),
                                                len(idx_b), mn, mb, se, limit, regressed))


def _compare_seeds(cmp: Comparison, N: _Side, B: _Side, tol: Tolerances, label: str,
                   pairs: List[Tuple[int, int]]) -> None:
    """Seed by seed: each member's run number against the same seed's in the baseline."""
    cmp.n_paired += len(pairs)
    for i, j in pairs:
        for name in cmp.compared:
            xn = _run_scalar(N.ds, name, N.values(name)[i])
            xb = _run_scalar(B.ds, name, B.values(name)[j])
            if xn == xb or (math.isnan(xn) and math.isnan(xb)):
                continue
            limit = float(tol.variables[name].limit(np.asarray(xb)))
            d = abs(xn - xb)
            ratio = d / limit if limit > 0 else (math.inf if d > 0 else 0.0)
            if not math.isnan(ratio) and ratio > cmp.seed_worst[0]:
                cmp.seed_worst = (ratio, name)
            if math.isnan(xn) or math.isnan(xb) or not d <= limit:
                cmp.seed_changes.append(SeedChange(N.ids[i], N.labels[i], label, name, _scalar_what(N.ds, name),
                                                   xb, xn, limit))


def _run_scalar(ds: xr.Dataset, name: str, values: np.ndarray) -> float:
    """One number of a run's variable: itself (a scalar), the mean over the outer fibers and
    the wavelengths (per-fiber variables) or over every element (the others)."""
    v = np.asarray(values, dtype=float)
    dims = ds[name].dims[1:]
    if "fiber" in dims:
        v = np.take(v, np.flatnonzero(outer_fibers(ds)), axis=dims.index("fiber"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return float(np.nanmean(v)) if v.ndim else float(v)


def _scalar_what(ds: xr.Dataset, name: str) -> str:
    dims = ds[name].dims[1:]
    if not dims:
        return ""
    if "fiber" in dims:
        return " (mean of outer fibers" + (", wavelengths)" if len(dims) > 1 else ")")
    return f" (mean over {', '.join(dims)})"


def _mean_se(v: np.ndarray) -> Tuple[float, float]:
    """Mean and standard error (sample standard deviation / sqrt(n)) of the finite values."""
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), math.inf
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size))
