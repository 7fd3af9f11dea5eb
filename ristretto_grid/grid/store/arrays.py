"""The store's Zarr arrays: creating, growing, widening, reading and writing rows along ``run``.

Every change of a file goes through Zarr's ``LocalStore`` (a temporary file renamed over the
old one), so a reader or a writer killed at any moment sees the old file or the new one.  A
string array too narrow for a value is rewritten beside the store and swapped in with two
renames (:meth:`_ArrayIO._widen`); :func:`_finish_swaps` completes or undoes a swap that a
killed writer left half done.
"""
from __future__ import annotations

import itertools
import os
import shutil
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import zarr

from .layout import (META_WIDTH, RUN, STR_MIN_WIDTH, _compressors, _encode, _fill, _fill_value, _quiet, _str_list,
                     _width_for, _width_of, consolidate)


class _ArrayIO:
    """Mixin of :class:`~.core.Store`: the arrays of the group and their rows along ``run``.

    Expects ``path``, ``group``, ``format``, ``run_chunk``, ``run_shard`` and ``_cache``.
    """

    def arrays(self) -> Dict[str, Any]:
        """name -> zarr array (cached; refreshed after every change of structure)."""
        if self._cache is None:
            self._cache = {name: arr for name, arr in self.group.arrays()}
        return self._cache

    def _changed(self) -> None:
        self._cache = None
        consolidate(self.path)

    def _dims(self, arr: Any) -> tuple:
        return tuple(arr.metadata.dimension_names or ())

    def dim_sizes(self) -> Dict[str, int]:
        sizes: Dict[str, int] = {}
        for arr in self.arrays().values():
            for d, s in zip(self._dims(arr), arr.shape):
                sizes[d] = max(sizes.get(d, 0), s)
        return sizes

    # ----------------------------------------------------------------- structure
    def _create(self, name: str, dims: tuple, shape: tuple, kind: str, attrs: Mapping[str, Any],
                chunks: Optional[tuple] = None, dtype: Any = None, width: Optional[int] = None) -> Any:
        """Create array ``name`` of ``kind`` (str, float, int, bool), chunked along ``run``
        by ``run_chunk`` and whole along other dimensions (unless ``chunks`` says otherwise)."""
        at = dict(attrs)
        fill: Any = _fill(kind)
        if kind == "str":
            if self.format >= 2:
                dt: Any = f"S{width or META_WIDTH.get(name, STR_MIN_WIDTH)}"
                fill = b""
                at["_Encoding"] = "utf-8"
            else:
                dt = str
        else:
            dt = {"float": np.float64, "int": np.int64, "bool": bool}[kind] if dtype is None else dtype
        if kind == "float":
            # NaN as xarray encodes it for zarr v3 (always the 8-byte double, also for float32:
            # xarray's FillValueCoder.decode unpacks '<d' whatever the dtype)
            at["_FillValue"] = "AAAAAAAA+H8="
        shards = None
        if chunks is None:
            along = self.run_chunk if self.format >= 2 else 1
            chunks = tuple(along if d == RUN else max(1, s) for d, s in zip(dims, shape))
        if self.format >= 2 and dims[:1] == (RUN,):
            shards = (self.run_shard or chunks[0],) + tuple(chunks[1:])
        with _quiet():
            return self.group.create_array(name, shape=shape, chunks=chunks, shards=shards, dtype=dt,
                                           fill_value=fill, dimension_names=dims, attributes=at,
                                           **_compressors(self.format))

    def _write_new(self, name: str, values: Any, kind: str, attrs: Mapping[str, Any]) -> Any:
        """Create a 1-D array along run holding ``values``."""
        n = len(values)
        if kind == "str":
            vals = [str(v) for v in values]
            width = _width_of(vals)
            arr = self._create(name, (RUN,), (n,), "str", attrs, width=width)
            arr[:] = _encode(vals, width) if self.format >= 2 else np.asarray(vals, dtype=object)
        else:
            arr = self._create(name, (RUN,), (n,), kind, attrs)
            arr[:] = np.asarray(values)
        return arr

    def _grow_dim(self, dim: str, size: int) -> None:
        for arr in self.arrays().values():
            dims = self._dims(arr)
            if dim in dims:
                shape = list(arr.shape)
                j = dims.index(dim)
                if shape[j] < size:
                    shape[j] = size
                    arr.resize(tuple(shape))

    def _widen(self, name: str, n_bytes: int) -> Any:
        """Rewrite string array ``name`` wide enough for ``n_bytes``; returns the new array.

        Built beside the store (``.<store>.widen-<name>``) and swapped in with two renames;
        :func:`_finish_swaps` completes or undoes a swap a killed writer left half done."""
        old = self.arrays()[name]
        width = _width_for(n_bytes)
        values, _ = self._read_rows(old)
        side = self.path.parent / f".{self.path.name}.widen-{name}"
        trash = self.path.parent / f".{self.path.name}.trash-{name}"
        shutil.rmtree(side, ignore_errors=True)
        try:
            with _quiet():
                new = zarr.create_array(str(side), shape=old.shape, chunks=old.chunks, shards=old.shards,
                                        dtype=f"S{width}", fill_value=b"", zarr_format=3,
                                        dimension_names=self._dims(old), attributes=dict(old.attrs),
                                        **_compressors(self.format))
                new[...] = _encode(_str_list(values), width).reshape(old.shape)
        except BaseException:
            shutil.rmtree(side, ignore_errors=True)
            raise
        os.rename(self.path / name, trash)
        os.rename(side, self.path / name)
        shutil.rmtree(trash, ignore_errors=True)
        self._changed()
        return self.arrays()[name]

    def _set_coordinates_attr(self) -> None:
        """The group attribute ``coordinates``: what plain xarray makes coordinates."""
        names = list(self.group.attrs.get("run_coords", [])) + ["fiber_is_central", "fiber_angle_deg"]
        names += list(self.group.attrs.get("shared_coords", []))
        names += sorted(n for n in self.arrays() if n.startswith("run_") and n != "run_wall_s")
        seen: List[str] = []
        for n in names:
            if n in self.arrays() and n not in seen:
                seen.append(n)
        self.group.attrs["coordinates"] = " ".join(seen)

    # ----------------------------------------------------------------- rows along run
    def _read_rows(self, arr: Any) -> Tuple[np.ndarray, np.ndarray]:
        """(values, damaged) of an array along run: a chunk that cannot be read (checksum
        error, truncated shard) gives fill values and ``damaged`` True for its runs."""
        return self._read_span(arr, 0, int(arr.shape[0]))

    def _read_span(self, arr: Any, lo: int, hi: int, raw: bool = False) -> Tuple[np.ndarray, np.ndarray]:
        """(values, damaged) of the rows ``[lo, hi)`` of an array along run, read whole or,
        where that fails, chunk by chunk: an unreadable chunk gives fill values and
        ``damaged`` True for its runs.  Strings come as ``str`` objects, or (``raw``) as
        stored (fixed-width bytes), ready to be written back."""
        n = hi - lo
        is_str = arr.dtype.kind in "SOUT"
        try:
            with _quiet():
                v = arr[lo:hi]
            if is_str and not raw:
                v = np.asarray(_str_list(v), dtype=object).reshape(v.shape)
            return v, np.zeros(n, dtype=bool)
        except Exception:
            pass
        step = max(1, int(arr.chunks[0]))
        if is_str:
            out = np.empty((n,) + tuple(arr.shape[1:]), dtype=arr.dtype if raw else object)
        else:
            out = np.empty((n,) + tuple(arr.shape[1:]), dtype=arr.dtype)
        bad = np.zeros(n, dtype=bool)
        a = lo // step * step            # chunk boundaries along run
        while a < hi:
            b = min(hi, a + step)
            c, d = max(a, lo), b
            try:
                with _quiet():
                    v = arr[c:d]
                out[c - lo:d - lo] = v if raw or not is_str else np.asarray(_str_list(v), dtype=object).reshape(v.shape)
            except Exception:
                out[c - lo:d - lo] = _fill_of(arr, raw)
                bad[c - lo:d - lo] = True
            a = b
        return out, bad

    def _write_rows(self, name: str, idx: Sequence[int], rows: Any) -> None:
        """Write rows at the (sorted, unique) run indices ``idx``, one block per contiguous
        range; strings widen their array first when needed."""
        arr = self.arrays()[name]
        if arr.dtype.kind in "SOUT":
            arr, data = self._encode_rows(name, arr, rows)
        else:
            data = np.asarray(rows, dtype=arr.dtype)
        try:
            self._write_ranges(arr, idx, data)
        except OSError:
            raise
        except Exception:
            # A chunk the write has to read (a checksum error, a truncated shard): rewrite
            # every shard the rows touch from what is still readable.
            if arr.shards is None:
                raise
            self._rewrite_shards(name, arr, idx, data)

    def _write_ranges(self, arr: Any, idx: Sequence[int], data: Any) -> None:
        ranges = _ranges(idx)
        with _quiet():
            if len(ranges) > 1:
                # Runs with gaps between them (a resume, retries): one read-modify-write of
                # their span, i.e. one rewrite per shard, not one per contiguous range.
                lo, hi = ranges[0][0], ranges[-1][1]
                try:
                    cur = np.asarray(arr[lo:hi])
                except Exception:    # an unreadable chunk in the span: range by range
                    cur = None
                if cur is not None:
                    cur[np.asarray(idx) - lo] = data
                    arr[lo:hi] = cur
                    return
            k = 0
            for lo, hi in ranges:
                arr[lo:hi] = data[k:k + hi - lo]
                k += hi - lo

    def _rewrite_shards(self, name: str, arr: Any, idx: Sequence[int], data: Any) -> None:
        """Write rows ``idx`` of the sharded array ``name`` by rewriting every shard file
        they touch: what is readable of the shards is kept, an unreadable chunk becomes fill
        values (an unreadable ``status``: the statuses its runs' checksums prove, else not
        done).  The shards are written into a copy of the array beside the store
        (``.<store>.rewrite-<name>``, same metadata) and each renamed over the old file, so
        that a writer killed meanwhile leaves every shard either old or new."""
        grid = tuple(int(g) for g in arr.metadata.chunk_grid.chunk_shape)    # shard shape
        n = int(arr.shape[0])
        lo = int(idx[0]) // grid[0] * grid[0]
        hi = min(n, (int(idx[-1]) // grid[0] + 1) * grid[0])
        cur, bad = self._read_span(arr, lo, hi, raw=True)
        if name == "status" and bad.any():
            lost = [int(i) for i in np.flatnonzero(bad) + lo]
            found = self._recover_statuses(lost)
            if found:
                keys = sorted(found)
                cur[np.asarray(keys) - lo] = _encode([found[i] for i in keys], arr.dtype.itemsize)
        cur[np.asarray(idx) - lo] = data
        side = self.path.parent / f".{self.path.name}.rewrite-{name}"
        shutil.rmtree(side, ignore_errors=True)
        try:
            side.mkdir()
            shutil.copyfile(self.path / name / "zarr.json", side / "zarr.json")
            with _quiet():
                new = zarr.open_array(str(side), mode="r+")
                new[lo:hi] = cur
            ranges = [range(lo // grid[0], -(-hi // grid[0]))]
            ranges += [range(-(-int(s) // g)) for s, g in zip(arr.shape[1:], grid[1:])]
            for coords in itertools.product(*ranges):
                key = arr.metadata.encode_chunk_key(tuple(coords))
                src, dst = side / key, self.path / name / key
                if src.exists():
                    dst.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(src, dst)
                elif dst.exists():       # all fill values: Zarr stores no shard
                    dst.unlink()
        finally:
            shutil.rmtree(side, ignore_errors=True)

    def _encode_rows(self, name: str, arr: Any, rows: Any) -> Tuple[Any, Any]:
        """(array, data) to write string ``rows`` into ``arr``: fixed-width bytes (the array
        widened first when a value is longer than its width) or, format 1, ``str`` objects."""
        obj = np.asarray(rows, dtype=object)
        if obj.ndim == 0:
            obj = obj.reshape(1)
        vals = _str_list(obj)
        if arr.dtype.kind == "S":
            need = max(len(v.encode("utf-8")) for v in vals)
            if need > arr.dtype.itemsize:
                arr = self._widen(name, need)
            return arr, _encode(vals, arr.dtype.itemsize).reshape(obj.shape)
        return arr, np.asarray(vals, dtype=object).reshape(obj.shape)


def _ranges(idx: Sequence[int]) -> List[Tuple[int, int]]:
    """The contiguous ``[lo, hi)`` ranges of the sorted indices ``idx``."""
    out: List[Tuple[int, int]] = []
    for i in idx:
        if out and out[-1][1] == i:
            out[-1] = (out[-1][0], i + 1)
        else:
            out.append((i, i + 1))
    return out


def _fill_of(arr: Any, raw: bool) -> Any:
    """The fill value of ``arr`` as :meth:`_ArrayIO._read_span` hands it out."""
    if arr.dtype.kind in "SOUT":
        return b"" if raw and arr.dtype.kind == "S" else ""
    return _fill_value(arr)


def _finish_swaps(path: Path) -> None:
    """Complete or undo the array swaps of :meth:`_ArrayIO._widen` a killed writer left, and
    remove the side copies of shard rewrites (:meth:`_ArrayIO._rewrite_shards`) it left."""
    path = Path(path)
    for trash in path.parent.glob(f".{path.name}.trash-*"):
        name = trash.name.split(".trash-", 1)[1]
        side = path.parent / f".{path.name}.widen-{name}"
        if not (path / name).exists():
            if side.exists():
                os.rename(side, path / name)        # killed between the two renames: finish
            else:
                os.rename(trash, path / name)       # nothing to put in its place: undo
                continue
        shutil.rmtree(trash, ignore_errors=True)
    for side in path.parent.glob(f".{path.name}.widen-*"):
        shutil.rmtree(side, ignore_errors=True)     # killed while building: the old array stands
    for side in path.parent.glob(f".{path.name}.rewrite-*"):
        shutil.rmtree(side, ignore_errors=True)     # each shard is the old one or the new one
