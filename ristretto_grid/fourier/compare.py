"""Comparison of end-to-end results with the Fourier model at the same configurations.

``compare_with_fourier(ds_e2e)`` takes a results store opened with
:func:`ristretto_grid.grid.store.open_store` (dimension ``run``, the resolved config of each
run in ``config_yaml``) or a single record plus its config, evaluates the Fourier model of
every run that is ``ok`` with the very same config, and returns a Dataset along ``run``
(the store's run coordinates kept) with, for each compared quantity ``q``:

``q_e2e``, ``q_fourier`` and ``q_ratio = q_e2e / q_fourier``

for ``q`` in ``wfe_nm``, ``wfe_low_order_nm``, ``rho_star_mean``, ``rho_planet_mean``,
``relative_integration_time`` (dims ``(run,)``) and ``strehl``, ``rho_star_outer``,
``rho_planet_outer`` (the outer-fiber means, dims ``(run, wavelength)``). The Fourier
per-term WFE is included as ``wfe_term_nm_fourier (run, term, wavelength)``. Runs that are not
``ok`` in the e2e store are NaN; a run whose Fourier evaluation fails (for instance a config
stored under an older schema) is NaN with ``status_fourier``/``reason_fourier`` saying why. The e2e ``wfe_nm`` (achromatic residual OPD) is compared
with the Fourier WFE at ``piaan.lambda0_m``.
"""
from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import xarray as xr
import yaml

from .. import record
from .model import TERMS, simulate_fourier

SCALARS = ("wfe_nm", "wfe_low_order_nm", "rho_star_mean", "rho_planet_mean", "relative_integration_time")
SPECTRAL = ("strehl", "rho_star_outer", "rho_planet_outer")


def _configs_of(ds: xr.Dataset) -> List[Dict[str, Any]]:
    if "config_yaml" not in ds:
        raise ValueError("the dataset has no config_yaml: pass configs= (one config per run)")
    vals = np.atleast_1d(np.asarray(ds["config_yaml"].values))
    return [yaml.safe_load(str(v)) for v in vals]


def _spectral(ds: xr.Dataset, name: str) -> np.ndarray:
    if name == "strehl":
        return np.asarray(ds["strehl"].values, dtype=float) if "strehl" in ds else None
    base = name.replace("_outer", "")
    if base not in ds:
        return None
    v = np.asarray(ds[base].transpose(..., "fiber", "wavelength").values, dtype=float)
    return np.nanmean(v[..., 1:, :], axis=-2)


def compare_with_fourier(ds_e2e: xr.Dataset, configs: Optional[Sequence[Dict[str, Any]]] = None) -> xr.Dataset:
    """Ratios e2e / Fourier per run (module docstring).

    ``ds_e2e``: an opened store (dimension ``run``) or one record (no ``run`` dimension, then
    ``configs=[config]``). ``configs``: one config (plain dict) per run, overriding
    ``config_yaml``.
    """
    single = "run" not in ds_e2e.dims
    ds = ds_e2e.expand_dims("run") if single else ds_e2e
    cfgs = list(configs) if configs is not None else _configs_of(ds)
    n = ds.sizes["run"]
    if len(cfgs) != n:
        raise ValueError(f"{len(cfgs)} configs for {n} runs")
    wl = np.asarray(ds["wavelength"].values, dtype=float)
    nw = wl.size
    status = np.asarray(ds["status"].values).astype(str) if "status" in ds else np.full(n, "ok")
    four: Dict[str, np.ndarray] = {q: np.full(n, np.nan) for q in SCALARS}
    four.update({q: np.full((n, nw), np.nan) for q in SPECTRAL})
    terms = np.full((n, len(TERMS), nw), np.nan)
    fstatus = np.full(n, "", dtype=object)
    freason = np.full(n, "", dtype=object)
    for i, cfg in enumerate(cfgs):
        if status[i] != record.STATUS_OK:
            continue
        try:
            rec = simulate_fourier(cfg)
        except Exception as exc:   # e.g. a config stored under an older schema
            fstatus[i], freason[i] = record.STATUS_FAILED, f"{type(exc).__name__}: {exc}"
            continue
        fstatus[i] = str(rec["status"].values)
        freason[i] = str(rec["reason"].values)
        if fstatus[i] != record.STATUS_OK:
            continue
        for q in SCALARS:
            four[q][i] = float(rec[q].values)
        for q in SPECTRAL:
            four[q][i] = _spectral(rec, q)
        terms[i] = rec["wfe_term_nm"].values
    out = {}
    for q in SCALARS:
        e = np.asarray(ds[q].values, dtype=float).reshape(n) if q in ds else np.full(n, np.nan)
        e = np.where(status == record.STATUS_OK, e, np.nan)
        out[f"{q}_e2e"] = ("run", e)
        out[f"{q}_fourier"] = ("run", four[q])
        with np.errstate(invalid="ignore", divide="ignore"):
            out[f"{q}_ratio"] = ("run", e / four[q])
    for q in SPECTRAL:
        e = _spectral(ds, q)
        e = np.full((n, nw), np.nan) if e is None else np.where((status == record.STATUS_OK)[:, None], e.reshape(n, nw), np.nan)
        out[f"{q}_e2e"] = (("run", "wavelength"), e)
        out[f"{q}_fourier"] = (("run", "wavelength"), four[q])
        with np.errstate(invalid="ignore", divide="ignore"):
            out[f"{q}_ratio"] = (("run", "wavelength"), e / four[q])
    out["wfe_term_nm_fourier"] = (("run", "term", "wavelength"), terms)
    out["status_e2e"] = ("run", status.astype(object))
    out["status_fourier"] = ("run", fstatus)
    out["reason_fourier"] = ("run", freason)
    coords = {"wavelength": wl, "term": list(TERMS)}
    if "run" in ds.coords:
        coords["run"] = ds["run"].values
    for name, c in ds.coords.items():
        if c.dims == ("run",) and name != "run":
            coords[name] = ("run", c.values)
    res = xr.Dataset(out, coords=coords,
                     attrs={"description": "end-to-end / Fourier model at the same configurations",
                            "ratio": "q_ratio = q_e2e / q_fourier"})
    return res.isel(run=0) if single else res
