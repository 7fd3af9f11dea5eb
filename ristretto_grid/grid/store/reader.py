"""Reading a store: run statuses and bookkeeping, the store as an xarray Dataset, the cube.

:func:`open_store` is what notebooks and the analysis use (any number of readers may open a
store while its sweep writes); :class:`_StoreReading` gives :class:`~.core.Store` the
statuses, identities and configs of the runs.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Tuple

import numpy as np
import pandas as pd
import xarray as xr

from ...config import run_id
from .layout import DONE_STATUSES, PENDING, RUN, StoreUnreadable, _is_store, _quiet, _str_list, load_config_yaml


class _StoreReading:
    """Mixin of :class:`~.core.Store`: the runs' identities, statuses and configs."""

    @property
    def attrs(self) -> Dict[str, Any]:
        return dict(self.group.attrs)

    def __len__(self) -> int:
        return int(self.group[RUN].shape[0])

    @property
    def run_ids(self) -> List[str]:
        """The runs' identities.  A run in an unreadable chunk of ``run`` gets the identity
        of its stored config (the identity is a hash of the config); StoreUnreadable when
        that cannot be done (the store cannot be matched with a plan then)."""
        values, bad = self._read_rows(self.arrays()[RUN])
        ids = _str_list(values)
        if bad.any():
            found = self._recover_run_ids(ids, bad)
            lost = [int(i) for i in np.flatnonzero(bad) if int(i) not in found]
            if lost:
                raise StoreUnreadable(f"{self.path}: the identities of {len(lost)} runs (indices {lost[0]}-{lost[-1]}) "
                                      f"cannot be read (damaged chunk of {self.path / RUN}, and of their configs); "
                                      "the store cannot be resumed or listed: sweep into a new store")
            ids = [found.get(i, r) for i, r in enumerate(ids)]
        return ids

    def _recover_run_ids(self, ids: List[str], bad: np.ndarray) -> Dict[int, str]:
        """Identities of the runs ``bad`` from their stored configs: index -> identity.  None
        where the configs of up to 20 readable runs do not give their stored identities back
        (a config that no longer hashes to its identity)."""
        texts, cfg_bad = self._read_rows(self.arrays()["config_yaml"])
        texts = _str_list(texts)
        try:
            sample = [int(i) for i in np.flatnonzero(~bad & ~cfg_bad)][:20]
            if any(ids[i] and run_id(load_config_yaml(texts[i])) != ids[i] for i in sample):
                return {}
            return {int(i): run_id(load_config_yaml(texts[i])) for i in np.flatnonzero(bad)
                    if not cfg_bad[i] and texts[i]}
        except Exception:     # a config that does not load: no identity from it
            return {}

    def strings(self, name: str) -> List[str]:
        """A string variable along ``run`` as a list of ``str`` ("" in an unreadable chunk)."""
        return _str_list(self._read_rows(self.arrays()[name])[0])

    def statuses(self) -> List[str]:
        """Status of every run ("" = not done).  A run in an unreadable chunk of ``status``
        has the status its checksum proves (the checksum covers the status), else it is
        not done."""
        values, bad = self._read_rows(self.arrays()["status"])
        out = _str_list(values)
        if bad.any():
            found = self._recover_statuses(np.flatnonzero(bad))
            out = [found.get(i, PENDING) if b else s for i, (s, b) in enumerate(zip(out, bad))]
        return out

    def done(self) -> Dict[str, str]:
        """run_id -> status of the runs that are done."""
        return {r: s for r, s in zip(self.run_ids, self.statuses()) if s in DONE_STATUSES}

    def configs(self) -> List[Dict[str, Any]]:
        return [load_config_yaml(s) for s in self.strings("config_yaml")]


def open_store(path: Any, chunks: Any = None) -> xr.Dataset:
    """Open a results store as an xarray Dataset.

    Data variables are loaded lazily on access (``chunks=None``, fastest for a grid's worth
    of runs); pass ``chunks={}`` for Dask arrays chunked as stored (one run per chunk).

    Run coordinates (swept parameters) are coordinates; a per-run coordinate ``run_time``
    etc. becomes the 1-D coordinate ``time`` when all done runs share it.
    """
    return _finish_dataset(_raw_dataset(path, chunks))


def _raw_dataset(path: Any, chunks: Any = None, drop: Iterable[str] = ()) -> xr.Dataset:
    """The store as xarray opens it (variables lazy, nothing set as coordinate yet), but
    the variables ``drop``."""
    path = Path(path)
    if not _is_store(path):
        raise FileNotFoundError(f"no results store at {path}")
    drop = list(drop) or None
    with _quiet():
        try:
            ds = xr.open_zarr(str(path), consolidated=True, chunks=chunks, drop_variables=drop)
        except (KeyError, ValueError, FileNotFoundError):
            ds = xr.open_zarr(str(path), consolidated=False, chunks=chunks, drop_variables=drop)
    if "ristretto_store" not in ds.attrs:
        raise ValueError(f"{path} is not a ristretto_grid results store")
    return ds


def _finish_dataset(ds: xr.Dataset) -> xr.Dataset:
    """Run and shared coordinates set, strings plain, per-run coordinates collapsed."""
    names = [n for n in list(ds.attrs.get("run_coords", [])) + list(ds.attrs.get("shared_coords", []))
             if n in ds.data_vars]
    ds = ds.set_coords(names)
    ds = _plain_strings(ds)
    return _collapse_run_coords(ds)


def open_readable(store: Any, names: Optional[Iterable[str]] = None) -> Tuple[xr.Dataset, Dict[str, List[int]]]:
    """The :class:`~.core.Store` ``store`` as :func:`open_store` gives it, past damage:
    ``(dataset, unreadable)``.

    The arrays along run named in ``names`` (default: all of them), the run coordinates and
    every per-run coordinate are read now; an unreadable chunk of one gives fill values (NaN, "", 0) and
    its runs are listed in ``unreadable`` (array name -> run indices).  Those runs are not
    done in the dataset (``status`` empty), so that no table or figure shows numbers
    that cannot be trusted.  ``status`` has the statuses the runs' checksums prove where
    its own chunk cannot be read.  Raises where the store cannot be read at all (its run
    identities or metadata)."""
    ids = store.run_ids                 # StoreUnreadable (one line) when they cannot be read
    arrays = store.arrays()
    _, run_bad = store._read_rows(arrays[RUN])
    ds = _raw_dataset(store.path, drop=[RUN] if run_bad.any() else [])
    if run_bad.any():                   # identities from the runs' configs
        attrs = {k: v for k, v in arrays[RUN].attrs.items() if not k.startswith("_")}
        ds = ds.assign_coords({RUN: (RUN, np.asarray(ids, dtype=object), attrs)})
    want = set(arrays) if names is None else set(names) | {"status"}
    want |= {n for n in arrays if n.startswith("run_")} | set(store._run_coords())
    n_runs = len(store)
    unreadable: Dict[str, List[int]] = {RUN: [int(i) for i in np.flatnonzero(run_bad)]} if run_bad.any() else {}
    lost = np.zeros(n_runs, dtype=bool)
    for name in sorted(want):
        arr = arrays.get(name)
        if arr is None or name not in ds.variables or store._dims(arr)[:1] != (RUN,) or name == RUN:
            continue
        values, bad = store._read_rows(arr)
        if not bad.any():
            continue
        unreadable[name] = [int(i) for i in np.flatnonzero(bad[:n_runs])]
        if name != "status":
            lost[:n_runs] |= bad[:n_runs]
        var = ds[name].variable
        ds[name] = xr.Variable(var.dims, values, var.attrs)
    status = np.asarray(store.statuses(), dtype=object)
    status[lost] = PENDING
    ds["status"] = xr.Variable(ds["status"].dims, status, ds["status"].attrs)
    return _finish_dataset(ds), unreadable

def _plain_strings(ds: xr.Dataset) -> xr.Dataset:
    """Variable-length strings come back as numpy StringDType; hand out plain object arrays
    of str (what most code expects: .astype(str), pandas, yaml). They are small."""
    strs = {n: v for n, v in ds.variables.items() if v.dtype.kind == "T"}
    for n, v in strs.items():
        conv = xr.Variable(v.dims, _col(v.values), v.attrs)
        if n in ds.indexes:
            ds = ds.assign_coords({n: conv})
        elif n in ds.coords:
            ds = ds.assign_coords({n: conv})
        else:
            ds[n] = conv
    return ds


def _collapse_run_coords(ds: xr.Dataset) -> xr.Dataset:
    """Turn each per-run coordinate ``run_<dim>(run, dim)`` into the 1-D coordinate ``dim``
    when every done run that has the dimension shares it (else keep it, as a coordinate)."""
    status = np.asarray(_str_list(ds["status"].values), dtype=object)
    done = np.isin(status, list(DONE_STATUSES))
    for name in list(ds.variables):
        if not name.startswith("run_") or name == "run_wall_s":
            continue
        dim = name[4:]
        var = ds[name]
        if var.dims != (RUN, dim):
            continue
        vals_all = _col(var.values)
        if vals_all.dtype.kind == "O":
            has = np.array([any(x != "" for x in row) for row in vals_all], dtype=bool)
        else:
            has = np.isfinite(vals_all).any(axis=1)
        rows = vals_all[done & has]          # runs that have this dimension (not failed ones)
        attrs = dict(var.attrs)
        attrs["long_name"] = attrs.get("long_name", dim).replace(" (per run)", "")
        if rows.dtype.kind == "O":
            same = (len(rows) > 0 and bool(np.all(rows == rows[0]))
                    and not any(x == "" for x in rows[0].ravel()))
        else:
            same = len(rows) > 0 and bool(np.all(np.isfinite(rows))) and bool(np.all(rows == rows[0]))
        if same:
            vals = rows[0]
            if vals.dtype.kind == "f" and np.all(vals == np.round(vals)):
                vals = vals.astype(np.int64)
            ds = ds.drop_vars(name).assign_coords({dim: (dim, vals, attrs)})
        else:
            ds = ds.set_coords(name)
    return ds


def _col(values: Any) -> np.ndarray:
    """Values as an array, strings as an object array of ``str``."""
    v = np.asarray(values)
    return np.asarray(_str_list(v), dtype=object).reshape(v.shape) if v.dtype.kind in "OUT" else v


def cube(ds: xr.Dataset, dims: Optional[Iterable[str]] = None) -> xr.Dataset:
    """The store as a cube: one dimension per sweep axis instead of ``run``.

    ``dims`` defaults to the store's ``cube_dims`` (the first key of every sweep axis, e.g.
    condition x airmass x rate_hz x delay_frames for paper60; zipped keys such as ``gain``
    become coordinates on those dimensions).  Combinations the grid does not have are NaN.
    Raises ``ValueError`` when ``dims`` do not identify the runs uniquely.
    """
    dims = list(dims) if dims is not None else list(ds.attrs.get("cube_dims", []))
    if not dims:
        raise ValueError("the store has no sweep axes; pass dims=[...] (run coordinates)")
    missing = [d for d in dims if d not in ds.coords]
    if missing:
        raise ValueError(f"no run coordinate {missing}; available: {list(ds.attrs.get('run_coords', []))}")
    cols = [_col(ds[d].values) for d in dims]
    idx = pd.MultiIndex.from_arrays(cols, names=dims)
    if not idx.is_unique:
        dup = idx[idx.duplicated()][0]
        raise ValueError(f"runs are not unique on {dims} (e.g. {dict(zip(dims, dup))}); "
                         "pass dims= with more run coordinates")
    out = ds.assign_coords(run_id=(RUN, _col(ds[RUN].values))).drop_vars(RUN)
    for d, c in zip(dims, cols):
        out = out.assign_coords({d: (RUN, c, ds[d].attrs)})
    out = out.set_index({RUN: dims}).unstack(RUN)
    return out.transpose(*dims, ...)
