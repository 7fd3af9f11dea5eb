"""Rewriting a store of an older format (format 1: variable-length strings, one chunk per run
and variable, no checksum) as a format-2 store with the same values."""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import zarr

from .checksum import _finish, _sum_digests
from .core import Store
from .layout import (CHECKSUM, DONE_STATUSES, RUN, RUN_CHUNK, STORE_FORMAT, _encode, _kind_of, _quiet,
                     _run_shard, _str_list, _width_of)


def migrate(src: Any, dst: Any) -> Path:
    """Rewrite the store ``src`` (any format, e.g. format 1) as a format-2 store at ``dst``
    (sharded, fixed-width strings, checksums computed from the stored values, the 1-D
    coordinates of the record dimensions). Built beside ``dst`` and renamed into place;
    returns ``dst``.  ``src`` is not changed."""
    old = Store.open(src, mode="r")
    dst = Path(dst)
    if dst.exists():
        raise FileExistsError(f"{dst} exists")
    tmp = dst.with_name(f"{dst.name}.creating-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    n = len(old)
    chunk = RUN_CHUNK
    shard = _run_shard(n, chunk)
    with _quiet():
        g = zarr.open_group(str(tmp), mode="w-", zarr_format=3)
    attrs = {k: v for k, v in old.attrs.items() if k not in ("coordinates", "dim_coords")}
    attrs.update({"ristretto_store": STORE_FORMAT, "run_chunk": chunk, "run_shard": shard,
                  "migrated_from": {"path": str(Path(src).resolve()), "format": old.format}})
    g.attrs.update(attrs)
    new = Store(tmp, g)
    _copy_arrays(old, new)
    new._cache = None
    arrays = new.arrays()
    status = np.asarray(_str_list(arrays["status"][:]), dtype=object)
    done = np.isin(status, list(DONE_STATUSES))
    if CHECKSUM not in arrays:
        new._create_checksum(n)
        new._cache = None
    total = _sum_digests(((name, new.arrays()[name][...]) for name in new._written_names()), n)
    new.arrays()[CHECKSUM][:] = np.where(done, _finish(total), np.uint64(0))
    _rebuild_dim_coords(new, done)
    new._cache = None
    new._set_coordinates_attr()
    new._changed()
    os.replace(tmp, dst)
    return dst


def _copy_arrays(old: Store, new: Store) -> None:
    """Copy every array of ``old`` into ``new`` in ``new``'s layout (strings fixed-width)."""
    for name, arr in old.arrays().items():
        dims = old._dims(arr)
        values, _ = old._read_rows(arr) if dims[:1] == (RUN,) else (arr[...], None)
        at = {k: v for k, v in dict(arr.attrs).items() if k not in ("_Encoding", "_FillValue")}
        if values.dtype.kind in "SOUT":
            vals = _str_list(values)
            width = _width_of(vals)
            a = new._create(name, dims, values.shape, "str", at, width=width)
            a[...] = _encode(vals, width).reshape(values.shape)
        else:
            kind = _kind_of(values)
            a = new._create(name, dims, values.shape, kind, at, dtype=values.dtype)
            a[...] = values


def _rebuild_dim_coords(new: Store, done: np.ndarray) -> None:
    """The 1-D coordinates of the record dimensions, merged from the done runs' ``run_<dim>``
    rows (a float row without its NaN padding; a row of only NaN is skipped)."""
    for name in list(new.arrays()):
        arr = new.arrays()[name]
        dims = new._dims(arr)
        if not name.startswith("run_") or dims != (RUN, name[4:]) or arr.dtype.kind not in "fiu":
            continue
        rows = np.asarray(arr[...])
        for i in np.flatnonzero(done):
            row = rows[i]
            if row.dtype.kind == "f":
                keep = np.flatnonzero(np.isfinite(row))
                if not len(keep):
                    continue
                row = row[: keep[-1] + 1]
            new._merge_dim_coord(name[4:], row, dict(arr.attrs))
