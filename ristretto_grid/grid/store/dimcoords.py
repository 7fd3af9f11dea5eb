"""The 1-D coordinates of the record dimensions (``time``, ``mode``, ``psf_y``, ``psf_x``).

A record's coordinate along such a dimension is stored per run (``run_time(run, time)``) and
as the 1-D coordinate ``time``: the runs' common values while every stored run agrees, else
the sample index (its ``long_name`` says so).  The group attribute ``dim_coords`` remembers,
per dimension, which of the two it is (``mode``: ``common`` or ``index``) and its length.
"""
from __future__ import annotations

from typing import Any, Dict, Mapping, Sequence

import numpy as np

from .layout import _fill_value


class _DimCoords:
    """Mixin of :class:`~.core.Store`: keeps the 1-D coordinates of the record dimensions."""

    def _update_dim_coords(self, idx: Sequence[int], prepared: Mapping[int, tuple]) -> None:
        """Keep the 1-D coordinates of the record dimensions (time, mode, psf_y, psf_x):
        the runs' common values, or the sample index once runs disagree."""
        if self.format < 2:
            return
        for i in idx:
            layout = prepared[i][1]
            for name, (dims, values, attrs) in layout.items():
                if not name.startswith("run_") or len(dims) != 1 or dims[0] != name[4:]:
                    continue
                self._merge_dim_coord(dims[0], np.asarray(values), attrs)

    def _dim_state(self) -> Dict[str, Dict[str, Any]]:
        if self._coord_state is None:
            self._coord_state = {k: dict(v) for k, v in dict(self.group.attrs.get("dim_coords", {})).items()}
        return self._coord_state

    def _save_dim_state(self) -> None:
        self.group.attrs["dim_coords"] = {k: {"mode": v["mode"], "n": int(v["n"])} for k, v in self._dim_state().items()}

    def _merge_dim_coord(self, dim: str, values: np.ndarray, attrs: Mapping[str, Any]) -> None:
        """Merge one run's coordinate ``values`` along ``dim`` into the 1-D coordinate."""
        if values.dtype.kind not in "fiu":
            return
        arrays = self.arrays()
        size = self.dim_sizes().get(dim, len(values))
        state = self._dim_state()
        if dim not in arrays or dim not in state:
            self._start_dim_coord(dim, values, attrs, size)
            return
        st = state[dim]
        arr = arrays[dim]
        if st["mode"] == "common":
            if "values" not in st:
                st["values"] = np.asarray(arr[: st["n"]])
            cur = st["values"]
            m = min(len(cur), len(values))
            if np.array_equal(np.asarray(cur[:m], dtype=float), np.asarray(values[:m], dtype=float)):
                if len(values) > len(cur):          # a longer run: extend the common axis
                    full = np.full(arr.shape[0], _fill_value(arr), dtype=arr.dtype)
                    full[: len(values)] = values
                    arr[:] = full
                    st.update(n=len(values), values=np.asarray(values))
                    self._save_dim_state()
                return
            self._to_sample_index(dim, size)        # runs disagree
            return
        if size > st["n"]:                          # the index of a grown dimension
            arr[:] = np.arange(arr.shape[0])
            st["n"] = arr.shape[0]
            self._save_dim_state()

    def _start_dim_coord(self, dim: str, values: np.ndarray, attrs: Mapping[str, Any], size: int) -> None:
        """Create the 1-D coordinate of ``dim`` from the first run's ``values`` (``common``)."""
        if dim in self.arrays():
            del self.group[dim]
            self._cache = None
        at = {k: v for k, v in attrs.items() if isinstance(v, (str, int, float, bool))}
        at["long_name"] = str(at.get("long_name", dim)).replace(" (per run)", "")
        kind = "int" if values.dtype.kind in "iu" else "float"
        arr = self._create(dim, (dim,), (size,), kind, at)
        full = np.full(size, _fill_value(arr), dtype=arr.dtype)
        full[: len(values)] = values
        arr[:] = full
        self._dim_state()[dim] = {"mode": "common", "n": len(values), "values": np.asarray(values)}
        self._save_dim_state()
        self._changed()

    def _to_sample_index(self, dim: str, size: int) -> None:
        """Replace the 1-D coordinate of ``dim`` by the sample index (runs differ along it)."""
        del self.group[dim]
        self._cache = None
        arr = self._create(dim, (dim,), (size,), "int",
                           {"units": "1", "long_name": f"sample index along {dim} (runs differ: see run_{dim})"})
        arr[:] = np.arange(size)
        self._dim_state()[dim] = {"mode": "index", "n": size}
        self._save_dim_state()
        self._changed()
