"""Per-run summaries of a results store: the figures of merit as one row per run.

A store (:func:`ristretto_grid.grid.store.open_store`) has dimension ``run``; its swept
parameters are coordinates along ``run``.  This module reduces each run to the numbers the
figures and the notebook use:

``rho_star`` / ``rho_planet``  couplings [fraction of the star's / planet's light] averaged
                               over the 6 outer fibers (``fiber_is_central`` false) and over
                               the science wavelengths (SPEC introduction);
``strehl_730``                 long-exposure Strehl ratio at the wavelength nearest 730 nm;
``strehl``                     Strehl averaged over the science wavelengths;
``wfe_nm``                     residual wavefront error RMS [nm];
``t_rel``                      relative integration time, (rho_star/1e-4)(0.5/rho_planet)^2.

Runs that are not ``ok`` carry NaN in every number (their status says why), so a mean over
the ok runs of a grid point is NaN exactly when none of its runs is ok.

**Seed ensembles**: a *grid point* is the set of runs that share every run coordinate
(:func:`run_coord_names`) except ``seed``.  :func:`points_frame` (or
``runs_frame(ds, mean_over_seeds=True)``) gives one row per grid point: each number above as
the mean over the point's ok seeds and its standard error ``<q>_se`` (sample standard
deviation with ``ddof=1`` / sqrt(n), NaN when fewer than 2 ok seeds have the number).
"""
from __future__ import annotations

import hashlib
import json
import math
import warnings
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import xarray as xr
import pandas as pd

from .. import record as rrec
from ..config import physics_dict

#: Coordinates that never separate lines of a figure: the seed is averaged (ensemble),
#: the rest are bookkeeping of the store.
NOT_A_LINE = ("seed",)

LAMBDA_PSF_M = 730e-9


def str_values(values: Any) -> List[str]:
    """Plain Python strings of a (possibly numpy StringDType / object) array."""
    return [str(x) for x in np.asarray(values).ravel().tolist()]


def statuses(ds: xr.Dataset) -> np.ndarray:
    """Status of every run (object array of str; ``""`` = not done)."""
    if "status" not in ds:
        return np.full(ds.sizes.get("run", 1), rrec.STATUS_OK, dtype=object)
    return np.asarray(str_values(ds["status"].values), dtype=object)


def _nanmean(a: np.ndarray, axis: Any) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)   # all-NaN slices (failed runs) stay NaN
        return np.nanmean(a, axis=axis)


def outer_fibers(ds: xr.Dataset) -> np.ndarray:
    """Boolean mask along ``fiber`` of the outer (off-axis) fibers."""
    if "fiber_is_central" in ds.coords:
        return ~np.asarray(ds["fiber_is_central"].values, dtype=bool)
    return np.arange(ds.sizes["fiber"]) != 0


def outer_mean(ds: xr.Dataset, name: str = "rho_star", wavelengths: bool = True) -> xr.DataArray:
    """``name`` (dims ``fiber, wavelength``) averaged over the outer fibers, and over the
    wavelengths too when ``wavelengths`` (falls back on ``<name>_mean`` when the store has
    no per-fiber variable)."""
    if name not in ds:
        if wavelengths and f"{name}_mean" in ds:
            return ds[f"{name}_mean"].astype(float)
        raise KeyError(f"the store has no {name!r}")
    da = ds[name].isel(fiber=np.flatnonzero(outer_fibers(ds)))
    dims = ("fiber", "wavelength") if wavelengths else ("fiber",)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        out = da.astype(float).mean(dims, skipna=True)
    out.attrs = {"units": "1", "long_name": f"{name}, mean of the outer fibers" +
                 (" and the science wavelengths" if wavelengths else "")}
    return out


def strehl_at(ds: xr.Dataset, wavelength_m: float = LAMBDA_PSF_M) -> xr.DataArray:
    """Strehl ratio at the science wavelength nearest ``wavelength_m`` [m]."""
    return ds["strehl"].astype(float).sel(wavelength=wavelength_m, method="nearest")


def _scalar(ds: xr.Dataset, name: str) -> np.ndarray:
    n = ds.sizes["run"]
    if name not in ds:
        return np.full(n, np.nan)
    v = np.asarray(ds[name].values, dtype=float)
    return v.reshape(n, -1)[:, 0] if v.ndim > 1 else v.reshape(n)


def run_coord_names(ds: xr.Dataset) -> List[str]:
    """The store's coordinates along ``run`` (swept parameters), in store order."""
    names = [n for n in ds.attrs.get("run_coords", []) if n in ds.coords]
    names += [n for n, c in ds.coords.items() if c.dims == ("run",) and n not in names and n != "run"
              and not n.startswith("run_")]
    return names


#: The numbers of a run (module docstring), in the order of the frames' columns.
QUANTITIES = ("rho_star", "rho_planet", "strehl_730", "strehl", "wfe_nm", "t_rel")

#: Run coordinates that tell the members of a seed ensemble apart.
SEED_COORDS = ("seed",)


def runs_frame(ds: xr.Dataset, mean_over_seeds: bool = False):
    """One row per run (a pandas DataFrame indexed by run id): the run coordinates,
    ``status``, ``reason``, ``label`` and the numbers of the module docstring
    (:data:`QUANTITIES`; NaN for a run that is not ok).

    ``mean_over_seeds=True`` returns :func:`points_frame` instead: one row per grid point
    (the runs that differ only by their seed), each number the mean over the point's ok
    seeds with its standard error ``<q>_se``."""
    if mean_over_seeds:
        return points_frame(ds)

    n = ds.sizes["run"]
    cols: Dict[str, Any] = {}
    for name in run_coord_names(ds):
        v = np.asarray(ds[name].values)
        cols[name] = str_values(v) if v.dtype.kind in "OUST" else v
    cols["status"] = statuses(ds)
    cols["reason"] = str_values(ds["reason"].values) if "reason" in ds else [""] * n
    cols["label"] = str_values(ds["label"].values) if "label" in ds else [""] * n
    cols["rho_star"] = (np.asarray(outer_mean(ds, "rho_star").values, float)
                        if "rho_star" in ds or "rho_star_mean" in ds else np.full(n, np.nan))
    cols["rho_planet"] = (np.asarray(outer_mean(ds, "rho_planet").values, float)
                          if "rho_planet" in ds or "rho_planet_mean" in ds else np.full(n, np.nan))
    if "strehl" in ds:
        cols["strehl_730"] = np.asarray(strehl_at(ds).values, float)
        cols["strehl"] = _nanmean(np.asarray(ds["strehl"].values, float).reshape(n, -1), axis=1)
    else:
        cols["strehl_730"] = cols["strehl"] = np.full(n, np.nan)
    cols["wfe_nm"] = _scalar(ds, "wfe_nm")
    t_rel = _scalar(ds, "relative_integration_time")
    derived = np.array([rrec.relative_integration_time(a, b) for a, b in zip(cols["rho_star"], cols["rho_planet"])])
    cols["t_rel"] = np.where(np.isfinite(t_rel), t_rel, derived)
    ok = cols["status"] == rrec.STATUS_OK
    for name in QUANTITIES:
        cols[name] = np.where(ok, cols[name], np.nan)
    index = pd.Index(str_values(ds["run"].values), name="run")
    return pd.DataFrame(cols, index=index)


def point_coord_names(ds: xr.Dataset, frame: Any = None) -> List[str]:
    """The run coordinates that define a grid point: all of :func:`run_coord_names` except
    the seed (those present in ``frame`` when given)."""
    return [n for n in run_coord_names(ds) if n not in SEED_COORDS and (frame is None or n in frame)]


def _hashable(v: Any) -> Any:
    if isinstance(v, (float, np.floating)) and math.isnan(float(v)):
        return "nan"          # NaN != NaN: runs with a NaN coordinate still group together
    return v.item() if isinstance(v, np.generic) else v


def point_indices(ds: xr.Dataset, frame: Any = None) -> List[np.ndarray]:
    """Positions (along ``run``, i.e. rows of ``runs_frame(ds)``) of the runs of each grid
    point, points in the order of their first run in the store, runs in store order."""
    frame = runs_frame(ds) if frame is None else frame
    names = point_coord_names(ds, frame)
    if not names:
        return [np.arange(len(frame))] if len(frame) else []
    cols = [frame[n].to_numpy() for n in names]
    groups: Dict[tuple, List[int]] = {}
    for i in range(len(frame)):
        groups.setdefault(tuple(_hashable(c[i]) for c in cols), []).append(i)
    return [np.asarray(v, dtype=int) for v in groups.values()]


def point_of(ds: xr.Dataset, run: str, frame: Any = None) -> np.ndarray:
    """Positions of the runs of ``run``'s grid point (its seed ensemble, ``run`` included)."""
    frame = runs_frame(ds) if frame is None else frame
    i = list(frame.index).index(run)
    for idx in point_indices(ds, frame):
        if i in idx:
            return idx
    raise ValueError(f"run {run!r} is not in the store")   # pragma: no cover - every run has a point


def mean_se(values: Any) -> Tuple[float, float, int]:
    """(mean, standard error, n) of the finite values: the standard error is the sample
    standard deviation (``ddof=1``) / sqrt(n), NaN when n < 2; the mean NaN when n = 0."""
    v = np.asarray(values, dtype=float).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, 0
    if v.size == 1:
        return float(v[0]), math.nan, 1
    return float(v.mean()), float(v.std(ddof=1) / math.sqrt(v.size)), int(v.size)


#: Status order of a grid point, worst first (a point's status names its worst runs).
_WORST_FIRST = (rrec.STATUS_FAILED, rrec.STATUS_DIVERGED)


def point_status(statuses_of_point: Sequence[str]) -> str:
    """``ok`` when every run of the point is ok; else each kind of bad run with its count,
    worst first (failed, diverged, then not done / other): ``"diverged 1/3"``,
    ``"failed 1/3, not done 1/3"``."""
    st = [str(s) for s in statuses_of_point]
    n = len(st)
    if n and all(s == rrec.STATUS_OK for s in st):
        return rrec.STATUS_OK
    bad = [s for s in st if s != rrec.STATUS_OK]
    kinds = [k for k in _WORST_FIRST if k in bad]
    kinds += sorted({s for s in bad if s not in _WORST_FIRST})
    return ", ".join(f"{k or 'not done'} {bad.count(k)}/{n}" for k in kinds) if n else "no run"


def points_frame(ds: xr.Dataset, frame: Any = None):
    """One row per grid point (a pandas DataFrame, index ``point`` 0, 1, ...): the runs that
    share all run coordinates (:func:`run_coord_names`) except ``seed``.

    Columns: the point's coordinates (:func:`point_coord_names`); ``n_runs`` and ``n_ok``
    (runs of the point, ok ones); ``status`` (:func:`point_status`: ``ok`` when all are ok,
    else e.g. ``"diverged 1/3"``); ``reason`` (of its first run that is not ok, else "");
    for each ``q`` of :data:`QUANTITIES` the mean over the ok seeds ``q`` and its standard
    error ``q_se`` (sample standard deviation, ``ddof=1``, / sqrt(n); NaN when fewer than 2
    ok seeds have the number; ``q`` is NaN when none has); ``runs``: the tuple of the point's
    run ids, store order.  ``frame``: an already computed ``runs_frame(ds)``.
    ``runs_frame(ds, mean_over_seeds=True)`` is the same table.
    """
    frame = runs_frame(ds) if frame is None else frame
    names = point_coord_names(ds, frame)
    st = frame["status"].to_numpy()
    reason = frame["reason"].to_numpy() if "reason" in frame else np.full(len(frame), "", dtype=object)
    ids = list(frame.index)
    rows = []
    for idx in point_indices(ds, frame):
        row: Dict[str, Any] = {n: frame[n].iat[int(idx[0])] for n in names}
        ok = idx[st[idx] == rrec.STATUS_OK]
        row["n_runs"], row["n_ok"] = int(idx.size), int(ok.size)
        row["status"] = point_status(st[idx])
        bad = [i for i in idx if st[i] != rrec.STATUS_OK]
        row["reason"] = str(reason[bad[0]]) if bad else ""
        for q in QUANTITIES:
            m, se, _ = mean_se(frame[q].to_numpy(dtype=float)[ok]) if q in frame else (math.nan, math.nan, 0)
            row[q], row[f"{q}_se"] = m, se
        row["runs"] = tuple(ids[i] for i in idx)
        rows.append(row)
    cols = names + ["n_runs", "n_ok", "status", "reason"] + [c for q in QUANTITIES for c in (q, f"{q}_se")] + ["runs"]
    out = pd.DataFrame(rows, columns=cols)
    for n in names:                      # keep the coordinates' dtypes (bool, int) of the runs frame
        if len(out):
            try:
                out[n] = out[n].astype(frame[n].dtype)
            except (TypeError, ValueError):
                pass
    out.index.name = "point"
    return out


def varying(frame, names: Iterable[str]) -> List[str]:
    """Those of ``names`` that take more than one value among the rows of ``frame``."""
    return [n for n in names if n in frame and frame[n].nunique(dropna=False) > 1]


def determined_by(frame, name: str, by: Sequence[str]) -> bool:
    """True when ``name`` is a function of the columns ``by`` (e.g. wind of the condition)."""
    by = [b for b in by if b in frame and b != name]
    if not by:
        return False
    return bool((frame.groupby(by, dropna=False)[name].nunique(dropna=False) <= 1).all())


def line_keys(frame, x: str, panel: Optional[str], names: Optional[Iterable[str]] = None) -> List[str]:
    """Run coordinates that separate lines of a figure with axis ``x`` and panels ``panel``:
    the varying ones, except the seed (averaged), ``x``, ``panel`` and those determined by
    ``x`` or ``panel`` alone (``condition`` and ``wind_mps`` go with the seeing)."""
    names = list(names) if names is not None else [c for c in frame.columns if c not in
                                                  ("status", "reason", "label", "rho_star", "rho_planet",
                                                   "strehl_730", "strehl", "wfe_nm", "t_rel")]
    out = []
    for n in varying(frame, names):
        if n in (x, panel) or n in NOT_A_LINE:
            continue
        if determined_by(frame, n, [x]) or (panel and determined_by(frame, n, [panel])):
            continue
        out.append(n)
    return out


def describe_key(names: Sequence[str], values: Sequence[Any]) -> str:
    """Short legend text of a line: ``2 kHz, delay 1, gain 1``."""
    parts = []
    for n, v in zip(names, values):
        if n == "rate_hz":
            parts.append(f"{float(v) / 1e3:g} kHz")
        elif n == "delay_frames":
            parts.append(f"delay {int(v)}")
        elif n == "gain":
            parts.append(f"gain {float(v):g}")
        elif n == "airmass":
            parts.append(f"airmass {float(v):g}")
        else:
            parts.append(f"{n}={v:g}" if isinstance(v, (float, np.floating)) else f"{n}={v}")
    return ", ".join(parts) if parts else "all runs"


def select_run(ds: xr.Dataset, run: Optional[str] = None, sel: Optional[Mapping[str, Any]] = None,
               prefer_ok: bool = True) -> str:
    """Run id of a chosen run: ``run`` (a run id or a unique prefix of one), else the first run
    matching ``sel`` (coordinate -> value, compared as text or as numbers), ok runs first."""
    ids = str_values(ds["run"].values)
    if run:
        hits = [r for r in ids if r == run] or [r for r in ids if r.startswith(run)]
        if len(hits) != 1:
            raise ValueError(f"run {run!r} matches {len(hits)} runs of the store")
        return hits[0]
    frame = runs_frame(ds)
    mask = np.ones(len(frame), dtype=bool)
    for k, v in (sel or {}).items():
        if k not in frame:
            raise ValueError(f"no run coordinate {k!r}; available: {', '.join(run_coord_names(ds))}")
        col = frame[k].to_numpy()
        try:
            mask &= np.isclose(col.astype(float), float(v))
        except (TypeError, ValueError):
            mask &= np.asarray([str(c) == str(v) for c in col])
    if not mask.any():
        raise ValueError(f"no run matches {dict(sel or {})}")
    cand = np.flatnonzero(mask)
    if prefer_ok:
        ok = [i for i in cand if frame["status"].iat[i] == rrec.STATUS_OK]
        cand = ok or list(cand)
    return ids[cand[0]]


def parse_sel(items: Optional[Sequence[str]]) -> Dict[str, str]:
    """``["condition=p50", "airmass=1.0"]`` -> dict (values stay text)."""
    out: Dict[str, str] = {}
    for it in items or []:
        for part in str(it).split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise ValueError(f"selection {part!r} is not KEY=VALUE")
            k, v = part.split("=", 1)
            out[k.strip()] = v.strip()
    return out


def seedless_identity(config: Mapping[str, Any]) -> str:
    """Identity of a run without its seed: runs that share it form a seed ensemble."""
    phys = physics_dict(dict(config))
    phys.pop("seed", None)
    text = json.dumps(phys, sort_keys=True, separators=(",", ":"), default=float)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
