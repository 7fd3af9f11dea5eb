"""The planned runs of a store: creating it with every run pending, adding runs (``--extend``).

A new store is built beside its final name and renamed into place, so a killed creation
leaves no half-made store.  Extending grows every array along ``run`` before the ``run``
coordinate itself, so that :meth:`~.core.Store.repair` can cut back a killed extension.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Type, TypeVar

import numpy as np
import zarr

from ... import record as rrec
from ...config import ConfigError
from ..expand import coord_value
from .layout import (META, RUN, RUN_CHUNK, SKELETON, STORE_FORMAT, _coord_array, _fill_value, _kind_of, _quiet,
                     _run_shard, _wavelengths, config_yaml, coord_attrs)

_RUN_LONG_NAME = "run identity (hash of the resolved physics configuration)"
_STATUS_LONG_NAME = "run status: empty (not done), ok, diverged or failed"

_S = TypeVar("_S", bound="_PlannedRuns")


class _PlannedRuns:
    """Mixin of :class:`~.core.Store`: creating a store from a plan and extending it."""

    @classmethod
    def create(cls: Type[_S], path: Path, plan: Any, prov: Mapping[str, Any], command: str = "",
               run_chunk: Optional[int] = None) -> _S:
        """Create the store with every planned run pending (status empty).

        ``run_chunk``: runs per chunk along ``run`` (default :data:`RUN_CHUNK`)."""
        final = Path(path)
        if cls.exists(final) or final.exists():
            raise FileExistsError(f"{final} exists")
        final.parent.mkdir(parents=True, exist_ok=True)
        # A stale ``.creating-*`` folder of a killed creation is removed by the next one
        # (which holds the store's lock).
        for old in final.parent.glob(final.name + ".creating-*"):
            shutil.rmtree(old, ignore_errors=True)
        path = final.with_name(f"{final.name}.creating-{os.getpid()}")
        points = plan.points
        wl = _wavelengths(points)
        n = len(points)
        chunk = int(run_chunk or RUN_CHUNK)
        shard = _run_shard(n, chunk)
        with _quiet():
            g = zarr.open_group(str(path), mode="w-", zarr_format=3)
        g.attrs.update({"ristretto_store": STORE_FORMAT, "run_chunk": chunk, "run_shard": shard})
        store = cls(path, g)
        store._create_shared_axes(wl)
        store._create_planned(plan)
        store._create_bookkeeping(n)
        g.attrs.update(_store_attrs(plan, prov))
        store._set_coordinates_attr()
        store._changed()
        os.replace(path, final)
        return cls.open(final)

    def _create_shared_axes(self, wl: Sequence[float]) -> None:
        """The ``fiber`` coordinates and the science ``wavelength`` [m]."""
        fc = rrec.fiber_coords()
        _, u, ln = rrec.COORDS["fiber"]
        self._create("fiber", ("fiber",), (rrec.N_FIBERS,), "int", {"units": u, "long_name": ln})[:] = fc["fiber"]
        for name in ("fiber_is_central", "fiber_angle_deg"):
            _, u, ln = rrec.COORDS[name]
            vals = np.asarray(fc[name][1])
            self._create(name, ("fiber",), vals.shape, _kind_of(vals), {"units": u, "long_name": ln})[:] = vals
        _, u, ln = rrec.COORDS["wavelength"]
        self._create("wavelength", ("wavelength",), (len(wl),), "float", {"units": u, "long_name": ln})[:] = wl

    def _create_planned(self, plan: Any) -> None:
        """What is known of every run when it is planned: identity, coordinates, label, config."""
        points = plan.points
        self._write_new(RUN, [p.run_id for p in points], "str", {"long_name": _RUN_LONG_NAME})
        for name, cpath in plan.coord_names.items():
            values = _coord_array([p.coords[name] for p in points])
            kind = _kind_of(values)
            self._write_new(name, values, kind, coord_attrs(name, cpath, kind))
        self._write_new("label", [p.label for p in points], "str", {"long_name": META["label"][1]})
        self._write_new("config_yaml", [config_yaml(p.config) for p in points], "str",
                        {"long_name": META["config_yaml"][1]})
        self._write_new("instrument_id", [p.instrument_id for p in points], "str",
                        {"long_name": META["instrument_id"][1]})

    def _create_bookkeeping(self, n: int) -> None:
        """Status, checksum and bookkeeping arrays, all fill values: status "" = not done."""
        self._create("status", (RUN,), (n,), "str", {"long_name": _STATUS_LONG_NAME})
        self._create_checksum(n)
        for name, (kind, long_name) in META.items():
            if name not in SKELETON:
                self._create(name, (RUN,), (n,), kind, {"long_name": long_name})

    # ----------------------------------------------------------------- extend
    def add_points(self, points: Sequence[Any], plan: Any, command: str = "") -> None:
        """Append planned runs (``--extend``): pending, with their coordinates and configs."""
        if not points:
            return
        self._check_extension(points, plan)
        n_old = len(self)
        n_new = n_old + len(points)
        old_configs = self.configs()
        attrs = self.attrs
        # Every array along run is grown before the run coordinate itself, which is grown
        # and written last: a writer killed in between leaves a store that repair() cuts back.
        for name, arr in self.arrays().items():
            if self._dims(arr)[:1] == (RUN,) and name != RUN:
                arr.resize((n_new,) + tuple(arr.shape[1:]))
        self._cache = None
        idx = list(range(n_old, n_new))
        self._write_rows("label", idx, [p.label for p in points])
        self._write_rows("config_yaml", idx, [config_yaml(p.config) for p in points])
        self._write_rows("instrument_id", idx, [p.instrument_id for p in points])
        run_coords = list(attrs.get("run_coords", []))
        paths = dict(attrs.get("coord_paths", {}))
        for name, cpath in plan.coord_names.items():
            if self._extend_coord(name, cpath, points, old_configs, n_old):
                run_coords.append(name)
                paths[name] = cpath
        self._cache = None
        run = self.arrays()[RUN]
        run.resize((n_new,))
        self._cache = None
        self._write_rows(RUN, idx, [p.run_id for p in points])
        cube_dims = list(attrs.get("cube_dims", []))
        for d in plan.cube_dims:
            if d not in cube_dims:
                cube_dims.append(d)
        grids = list(attrs.get("grids", [attrs.get("grid")]))
        grids.append(plan.definition())
        self.group.attrs.update({"run_coords": run_coords, "coord_paths": paths,
                                 "cube_dims": cube_dims, "grids": grids})
        self._rc = None
        self._set_coordinates_attr()
        self._changed()

    def restore_planned(self, plan: Any) -> List[str]:
        """Write again, from ``plan``, the unreadable chunks of what was written for every
        run when it was planned (run coordinates, label, config, instrument identity): the
        rows of the plan's runs get their planned values, those of other runs (of a grid
        added with ``--extend`` and not in ``plan``) stay empty.  A resume does this before
        anything else; the checksums do not cover these arrays.  Returns the names rewritten."""
        arrays = self.arrays()
        ids = self.run_ids
        by_id = {p.run_id: p for p in plan.points}
        paths = dict(self.group.attrs.get("coord_paths", {}))
        planned = {"label": lambda p: p.label, "config_yaml": lambda p: config_yaml(p.config),
                   "instrument_id": lambda p: p.instrument_id}
        for name in self._run_coords():
            if name in paths:
                planned[name] = lambda p, n=name: p.coords[n] if n in p.coords else coord_value(p.config, paths[n])
        fixed: List[str] = []
        for name, value in planned.items():
            arr = arrays.get(name)
            if arr is None:
                continue
            _, bad = self._read_rows(arr)
            if not bad.any():
                continue
            rows = [int(i) for i in np.flatnonzero(bad) if ids[i] in by_id]
            is_str = arr.dtype.kind in "SOUT"
            if rows:
                vals = [value(by_id[ids[i]]) for i in rows]
                self._write_rows(name, rows, [str(v) for v in vals] if is_str else np.asarray(vals, dtype=arr.dtype))
            else:        # none of the plan's runs: the chunk becomes fill values
                first = int(np.flatnonzero(bad)[0])
                self._write_rows(name, [first], [""] if is_str else np.asarray([_fill_value(arr)], dtype=arr.dtype))
            fixed.append(name)
        return fixed

    def _check_extension(self, points: Sequence[Any], plan: Any) -> None:
        """Refuse new runs the store cannot hold, before changing anything."""
        wl = _wavelengths(points)
        stored_wl = np.asarray(self.group["wavelength"][:], dtype=float)
        if len(wl) != len(stored_wl) or not np.allclose(wl, stored_wl, rtol=1e-9):
            raise ConfigError(f"cannot extend {self.path}: its science wavelengths {stored_wl.tolist()} "
                              f"differ from the new runs' {list(wl)}")
        for name in plan.coord_names:
            if name in self.group:
                arr = self.group[name]
                if arr.dtype.kind not in "SOUT":
                    try:
                        np.asarray([p.coords[name] for p in points], dtype=arr.dtype)
                    except (TypeError, ValueError) as exc:
                        raise ConfigError(f"cannot extend {self.path}: coordinate {name} changes type") from exc

    def _extend_coord(self, name: str, cpath: str, points: Sequence[Any],
                      old_configs: List[Dict[str, Any]], n_old: int) -> bool:
        """Write run coordinate ``name`` of the new runs (indices ``n_old`` on); a coordinate
        the store lacks (a new axis) is created, the old runs' values read from their
        configs. True if created."""
        new_vals = [p.coords[name] for p in points]
        n_new = n_old + len(points)
        if name in self.group:
            arr = self.arrays()[name]
            if arr.dtype.kind in "SOUT":
                self._write_rows(name, list(range(n_old, n_new)), [str(v) for v in new_vals])
            else:
                self._write_rows(name, list(range(n_old, n_new)), np.asarray(new_vals, dtype=arr.dtype))
            return False
        vals = [coord_value(c, cpath) for c in old_configs] + new_vals
        values = _coord_array(vals)
        kind = _kind_of(values)
        self._write_new(name, values, kind, coord_attrs(name, cpath, kind))
        self._cache = None
        return True


def _store_attrs(plan: Any, prov: Mapping[str, Any]) -> Dict[str, Any]:
    """The attributes of a new store: its sweep's definition and the client's provenance."""
    definition = plan.definition()
    return {
        "title": f"ristretto_grid sweep {plan.grid_name}",
        "Conventions": "CF-1.10",
        "grid": definition,
        "grids": [definition],
        "cube_dims": list(plan.cube_dims),
        "run_coords": list(plan.coord_names),
        "coord_paths": dict(plan.coord_names),
        "code_version": prov["code_version"],
        "code_dirty": bool(prov["code_dirty"]),
        "package_versions": dict(prov["package_versions"]),
        "threadpools": list(prov.get("threadpools") or []),
        "created": prov["time"],
        "host": prov["host"],
        "history": [],
    }
