"""Writing finished runs: records laid out into the store's arrays, in batches, status last.

A batch (:meth:`_RunWriting.write_runs`) writes every data and bookkeeping array once (one
shard rewrite per variable per batch, not per run), then the runs' checksums, then their
statuses.  A writer killed between two of these leaves the batch's runs with an empty
``status``: not done, recomputed by the next sweep; runs stored before are untouched.
"""
from __future__ import annotations

import json
import warnings
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import xarray as xr

from ... import record as rrec
from .checksum import _finish, _sum_digests
from .layout import (CHECKSUM, record_chunks, DONE_STATUSES, META, RUN, SHARED_DIMS, _encode, _fill_value, _jsonable,
                     _kind_of, _str_list, _width_of)


class _RunWriting:
    """Mixin of :class:`~.core.Store`: checking, laying out and writing runs' records."""

    # ----------------------------------------------------------------- records
    def check_record(self, record: Any) -> Optional[str]:
        """Why a record cannot be stored (None when it can)."""
        if not isinstance(record, xr.Dataset):
            return f"the runner returned {type(record).__name__}, not an xarray.Dataset record"
        if record.sizes.get("fiber", rrec.N_FIBERS) != rrec.N_FIBERS:
            return f"record has {record.sizes['fiber']} fibers, expected {rrec.N_FIBERS}"
        if "wavelength" in record.coords:
            wl = np.asarray(record["wavelength"].values, dtype=float)
            stored = self._wavelength_m()
            if wl.shape != stored.shape or not np.allclose(wl, stored, rtol=1e-9):
                return f"record wavelengths {wl.tolist()} differ from the store's {stored.tolist()}"
        status = str(record["status"].values) if "status" in record else rrec.STATUS_OK
        if status not in DONE_STATUSES:
            return f"record status {status!r} is not one of {', '.join(DONE_STATUSES)}"
        if RUN in record.dims:
            return "a record must not have a 'run' dimension"
        return None

    def _layout_for(self, record: xr.Dataset) -> Dict[str, tuple]:
        """Store variable name -> (dims without run, values, attrs) for a record."""
        out: Dict[str, tuple] = {}
        for name, var in record.data_vars.items():
            if name == "status":
                continue
            out[name] = (tuple(var.dims), var.values, dict(var.attrs))
        for name, var in record.coords.items():
            if name in SHARED_DIMS or set(var.dims) <= set(SHARED_DIMS) and var.dims:
                continue
            if var.dims == (name,):      # index coordinate of a per-run dimension (time, mode, psf)
                attrs = dict(var.attrs)
                attrs["long_name"] = f"{attrs.get('long_name', name)} (per run)"
                out[f"run_{name}"] = ((name,), var.values, attrs)
            else:
                out[name] = (tuple(var.dims), var.values, dict(var.attrs))
        return out

    # ----------------------------------------------------------------- arrays for a record
    def _ensure(self, layout: Mapping[str, tuple], record: xr.Dataset) -> None:
        """Grow and create the arrays a record's ``layout`` needs (and its shared coordinates)."""
        sizes = self.dim_sizes()
        changed = self._grow_for(layout, sizes)
        changed = self._create_record_arrays(layout, sizes) or changed
        changed = self._create_shared_coords(record) or changed
        if changed:
            self._cache = None
            self._set_coordinates_attr()
            self._changed()

    def _grow_for(self, layout: Mapping[str, tuple], sizes: Dict[str, int]) -> bool:
        """Grow every dimension the record is longer along (``sizes`` updated); True if any."""
        changed = False
        for name, (dims, values, _) in layout.items():
            for d, s in zip(dims, np.shape(values)):
                if d in sizes and sizes[d] < s:
                    self._grow_dim(d, s)
                    sizes[d] = s
                    changed = True
        return changed

    def _create_record_arrays(self, layout: Mapping[str, tuple], sizes: Dict[str, int]) -> bool:
        """Create the record variables the store does not have yet (integers and booleans as
        float, so that a run without them is NaN); True if any."""
        changed = False
        n = len(self)
        for name, (dims, values, attrs) in layout.items():
            if name in self.arrays():
                continue
            values = np.asarray(values)
            kind = _kind_of(values)
            dtype = None
            if kind in ("int", "bool"):
                kind = "float"
            elif kind == "float" and values.dtype == np.float32:
                dtype = np.float32
            shape = (n,) + tuple(max(sizes.get(d, 0), s) for d, s in zip(dims, values.shape))
            for d, s in zip(dims, shape[1:]):
                sizes[d] = s
            if self.format >= 2:
                chunks = record_chunks(self.run_chunk, dims, values.shape, values.dtype.itemsize)
            else:
                chunks = (1,) + tuple(max(1, s) for s in values.shape)
            clean = {k: v for k, v in attrs.items() if isinstance(v, (str, int, float, bool, list))}
            self._create(name, (RUN,) + dims, shape, kind, clean, chunks=chunks, dtype=dtype)
            changed = True
        return changed

    def _create_shared_coords(self, record: xr.Dataset) -> bool:
        """Create the record's coordinates along fiber/wavelength the store lacks; True if any."""
        changed = False
        for name, var in record.coords.items():
            if name in SHARED_DIMS or name in self.arrays() or not var.dims or not set(var.dims) <= set(SHARED_DIMS):
                continue
            values = np.asarray(var.values)
            kind = _kind_of(values)
            at = {k: v for k, v in var.attrs.items() if isinstance(v, (str, int, float, bool))}
            if kind == "str":
                vals = _str_list(values)
                width = _width_of(vals)
                arr = self._create(name, tuple(var.dims), values.shape, kind, at, width=width)
                arr[...] = _encode(vals, width).reshape(values.shape) if self.format >= 2 else values
            else:
                arr = self._create(name, tuple(var.dims), values.shape, kind, at)
                arr[...] = values
            rc = list(self.group.attrs.get("shared_coords", []))
            self.group.attrs["shared_coords"] = rc + [name]
            changed = True
        return changed

    # ----------------------------------------------------------------- writing runs
    def write_run(self, index: int, record: xr.Dataset, meta: Mapping[str, Any]) -> str:
        """Write one run's record and bookkeeping at ``index``; ``status`` last. Returns it."""
        return self.write_runs([(index, record, meta)])[0]

    def _prepare(self, record: xr.Dataset, meta: Mapping[str, Any]) -> tuple:
        """(status, layout, meta) of a record, its arrays created or grown in the store."""
        status = str(record["status"].values) if "status" in record else rrec.STATUS_OK
        layout = self._layout_for(record)
        arrays = self.arrays()
        for name, (rdims, values, _) in layout.items():
            if name in arrays and self._dims(arrays[name])[:1] == (RUN,):
                sdims = self._dims(arrays[name])[1:]
                if set(rdims) != set(sdims) or len(rdims) != len(sdims):
                    raise ValueError(f"record variable {name} has dimensions {rdims}, the store's {sdims}")
        self._ensure(layout, record)
        meta = dict(meta)
        if "reason" in layout:
            meta.setdefault("reason", str(np.asarray(layout.pop("reason")[1])))
        meta.setdefault("record_attrs", json.dumps(_jsonable(record.attrs)))
        return status, layout, meta

    def _prepare_batch(self, items: Sequence[Tuple[int, xr.Dataset, Mapping[str, Any]]]
                       ) -> Tuple[Dict[int, tuple], List[int]]:
        """(index -> prepared run, indices in the order of ``items``); a record the store
        cannot hold is replaced by a ``failed`` one that says why."""
        prepared: Dict[int, tuple] = {}
        order: List[int] = []
        for index, record, meta in items:
            try:
                prepared[int(index)] = self._prepare(record, meta)
            except OSError:
                raise
            except Exception as exc:   # a record the store cannot hold
                wl = self._wavelength_m().tolist()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    failed = rrec.failed_record(rrec.STATUS_FAILED,
                                                f"could not store the record: {type(exc).__name__}: {exc}", wl)
                prepared[int(index)] = self._prepare(failed, meta)
            order.append(int(index))
        return prepared, order

    def write_runs(self, items: Sequence[Tuple[int, xr.Dataset, Mapping[str, Any]]]) -> List[str]:
        """Write a batch of runs ``(index, record, meta)``: every variable of the batch
        (one shard rewrite per variable), then their checksums, then their statuses.
        Returns the statuses, in the order of ``items``.

        A record the store cannot hold (a ``ValueError`` and the like while laying it out)
        is stored ``failed`` with the reason; an ``OSError`` (a full disk, a read-only file
        system) propagates, and the runs of the batch stay not done."""
        prepared, order = self._prepare_batch(items)
        idx = sorted(prepared)
        if not idx:
            return []
        arrays = self.arrays()
        statuses = [prepared[i][0] for i in idx]
        rows_by_name = {name: self._batch_rows(name, idx, prepared)
                        for name in self._written_names() if name != "status"}
        self._update_dim_coords(idx, prepared)
        # checksums of exactly what is written (status included)
        total = _sum_digests(list(rows_by_name.items()) + [("status", list(statuses))], len(idx))
        for name, rows in rows_by_name.items():
            self._write_rows(name, idx, rows)
        if CHECKSUM in arrays:
            self._write_rows(CHECKSUM, idx, _finish(total))
        self._write_rows("status", idx, statuses)
        by_index = dict(zip(idx, statuses))
        return [by_index[i] for i in order]

    def _batch_rows(self, name: str, idx: Sequence[int], prepared: Mapping[int, tuple]) -> Any:
        """The rows of array ``name`` for the runs ``idx``: each run's values (transposed to
        the store's order of dimensions), fill values where a run has none or is shorter."""
        arr = self.arrays()[name]
        dims = self._dims(arr)
        is_str = arr.dtype.kind in "SOUT"
        target = tuple(arr.shape[1:])
        if is_str:
            rows: Any = np.full((len(idx),) + target, "", dtype=object)
        else:
            rows = np.full((len(idx),) + target, _fill_value(arr), dtype=arr.dtype)
        for k, i in enumerate(idx):
            _, layout, meta = prepared[i]
            if name in META:
                v = meta.get(name)
                if v is not None:
                    rows[k] = str(v) if is_str else v
            elif name in layout:
                rdims, values, _ = layout[name]
                values = np.asarray(values)
                if rdims != dims[1:] and set(rdims) == set(dims[1:]):
                    values = np.transpose(values, [rdims.index(d) for d in dims[1:]])
                if is_str:
                    values = np.asarray(_str_list(values), dtype=object).reshape(values.shape)
                rows[(k,) + tuple(slice(0, s) for s in values.shape)] = values
        return rows

    def write_status(self, index: int, status: str) -> None:
        self._write_rows("status", [int(index)], [status])
