"""The :class:`Store`: read/write access to one results store, and the sweep's hooks on it.

:class:`Store` is composed of one mixin per concern: the arrays and their rows
(:mod:`.arrays`), the planned runs (:mod:`.planning`), writing runs (:mod:`.writer`), the
1-D coordinates of the record dimensions (:mod:`.dimcoords`), checksums (:mod:`.checksum`)
and reading the runs' statuses (:mod:`.reader`).  Here: opening a store and repairing one
a killed writer left, its history, and the per-run attempts the sweeper records.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import numpy as np
import zarr

from .arrays import _ArrayIO, _finish_swaps
from .checksum import _Integrity
from .dimcoords import _DimCoords
from .layout import PENDING, RUN, _is_store, _quiet, consolidate
from .planning import _PlannedRuns
from .reader import _StoreReading
from .writer import _RunWriting


class Store(_PlannedRuns, _RunWriting, _DimCoords, _Integrity, _StoreReading, _ArrayIO):
    """Read/write access to a results store (the sweep's client is the only writer)."""

    def __init__(self, path: Path, group: Any) -> None:
        self.path = Path(path)
        self.group = group
        self._cache: Optional[Dict[str, Any]] = None
        attrs = group.attrs
        self.format = int(attrs.get("ristretto_store", 1) or 1)
        self.run_chunk = int(attrs.get("run_chunk", 1))
        self.run_shard = int(attrs.get("run_shard", 0)) or None
        self._coord_state: Optional[Dict[str, Any]] = None
        self._wl: Optional[np.ndarray] = None       # science wavelengths, read once
        self._rc: Optional[List[str]] = None        # run coordinate names, re-read after a change

    # ----------------------------------------------------------------- open / repair
    @classmethod
    def exists(cls, path: Path) -> bool:
        return _is_store(path)

    @classmethod
    def open(cls, path: Path, mode: str = "r+") -> "Store":
        """Open the store at ``path``; a writer's open (``mode`` not ``r``) first completes
        the swaps and repairs the sizes a killed writer left."""
        path = Path(path)
        if not cls.exists(path):
            raise FileNotFoundError(f"no results store at {path}")
        if mode != "r":
            _finish_swaps(path)
        with _quiet():
            g = zarr.open_group(str(path), mode=mode, use_consolidated=False)
        if g.attrs.get("ristretto_store") is None:
            raise ValueError(f"{path} is a Zarr store but not a ristretto_grid results store")
        store = cls(path, g)
        if mode != "r":
            store.repair()
        return store

    def repair(self) -> bool:
        """Make array sizes consistent after a writer was killed during a change of
        structure: arrays along ``run`` longer than the ``run`` coordinate (an interrupted
        ``--extend``, which resizes ``run`` last) are cut back; arrays shorter than others
        along another dimension (an interrupted growth) are grown.  Unreadable chunks of
        ``run`` (identities from the configs) and of ``status`` (statuses from the
        checksums) are written again. True if it changed anything."""
        self._remove_partial_files()
        arrays = self.arrays()
        ids = self.run_ids
        _, lost = self._read_rows(arrays[RUN])
        if lost.any():           # identities recovered from the configs: written again
            idx = [int(i) for i in np.flatnonzero(lost)]
            self._write_rows(RUN, idx, [ids[i] for i in idx])
        n = len(ids)
        while n and ids[n - 1] == "":     # grown but its identities never written
            n -= 1
        if n != len(ids):
            arrays[RUN].resize((n,))
        sizes: Dict[str, int] = {}
        for name, arr in arrays.items():
            for d, size in zip(self._dims(arr), arr.shape):
                if d != RUN:
                    sizes[d] = max(sizes.get(d, 0), size)
        changed = False
        for name, arr in arrays.items():
            dims = self._dims(arr)
            if not dims:
                continue
            shape = tuple(n if d == RUN else sizes[d] for d in dims)
            if shape != tuple(arr.shape):
                arr.resize(shape)
                changed = True
        if changed or n != len(ids):
            self._changed()
        return self._rewrite_unreadable_status() or changed or n != len(ids)

    def _rewrite_unreadable_status(self) -> bool:
        """Write the unreadable chunks of ``status`` again: each run the status its checksum
        proves, the others not done (recomputed). True if there were any."""
        _, bad = self._read_rows(self.arrays()["status"])
        if not bad.any():
            return False
        idx = [int(i) for i in np.flatnonzero(bad)]
        found = self._recover_statuses(idx)
        self._write_rows("status", idx, [found.get(i, PENDING) for i in idx])
        return True

    def _remove_partial_files(self) -> None:
        """Delete the temporary files (``*.partial``) of writes that were killed."""
        for dirpath, _, files in os.walk(self.path):
            for f in files:
                if f.endswith(".partial"):
                    try:
                        os.unlink(os.path.join(dirpath, f))
                    except OSError:
                        pass

    # ----------------------------------------------------------------- cached metadata
    def _wavelength_m(self) -> np.ndarray:
        if self._wl is None:
            self._wl = np.asarray(self.arrays()["wavelength"][:], dtype=float)
        return self._wl

    def _run_coords(self) -> List[str]:
        if self._rc is None or self._cache is None:
            self._rc = list(self.group.attrs.get("run_coords", []))
        return self._rc

    # ----------------------------------------------------------------- history
    def log_command(self, entry: Mapping[str, Any]) -> None:
        """Append one entry (a sweep command run on the store) to the ``history`` attribute."""
        hist = list(self.group.attrs.get("history", []))
        hist.append(dict(entry))
        self.group.attrs["history"] = hist
        consolidate(self.path)

    def update_last_command(self, **fields: Any) -> None:
        """Add fields to the newest history entry (e.g. the workers' thread pools)."""
        hist = list(self.group.attrs.get("history", []))
        if hist:
            hist[-1] = {**hist[-1], **fields}
            self.group.attrs["history"] = hist
            consolidate(self.path)


# --------------------------------------------------------------------------- sweep hooks
def stored_attempts(store: Store) -> List[int]:
    """Times each run of ``store`` was started so far, across sweeps (0: never)."""
    values, _ = store._read_rows(store.arrays()["attempts"])    # an unreadable chunk: 0
    return [int(a) for a in np.asarray(values).reshape(-1)]


def note_attempt(store: Store, index: int, attempts: int) -> None:
    """Record, when run ``index`` starts, that it has now been started ``attempts`` times, so
    that a run computed again after its client was killed counts both starts."""
    store._write_rows("attempts", [int(index)], [int(attempts)])
