"""The results database: one Zarr (format 3) store per sweep, written only by the client.

Layout
------
Dimensions ``run`` (one per run identity), ``fiber`` (7), ``wavelength`` (the science
wavelengths [m]) and the other dimensions of the record (``time``, ``mode``, ``psf_y``,
``psf_x``; see :mod:`ristretto_grid.record`).  Every array along ``run`` is chunked 1 along
``run`` (one run = one chunk file per variable; Zarr writes each chunk file atomically).

* ``run`` (index coordinate): the run identity, :func:`ristretto_grid.config.run_id`.
* coordinates along ``run``: the swept parameters (``condition``, ``seeing_arcsec``,
  ``wind_mps``, ``airmass``, ``rate_hz``, ``delay_frames``, ``gain``, ``seed``, ``xao``,
  ``fidelity``, ``atmosphere``, ``duration_s``, ``model`` and one per extra axis), written
  when the run is planned.  Their names are listed in the attribute ``run_coords``.
* ``status`` (string): ``""`` until the run is stored, then ``ok``, ``diverged`` or
  ``failed``.  It is written *after* every other variable of the run, so a run whose
  ``status`` is empty is not done, whatever else its chunks hold, and is recomputed (and
  every one of its variables rewritten) by the next sweep on the store.
* per-run bookkeeping: ``label`` (the axis overrides of the point), ``config_yaml`` (the
  resolved config, YAML), ``instrument_id``, ``reason`` (why not ok; the error message),
  ``traceback``, ``host``, ``worker``, ``start_time``/``end_time`` (ISO 8601 UTC strings),
  ``run_wall_s`` (wall time of the task, process start and calibration included),
  ``attempts``, ``code_version``, ``record_attrs`` (JSON).
* the record's variables (``rho_star(run, fiber, wavelength)``, ``wfe_nm_t(run, time)``,
  ...), created when the first record that has them arrives.  NaN where a run has none.
  A record's coordinate along ``time``/``mode``/``psf_*`` is stored per run as
  ``run_time(run, time)`` etc.; :func:`open_store` turns it into the ordinary 1-D
  coordinate ``time`` when all done runs agree (else keeps the 2-D one).  A record longer
  along such a dimension than the store grows it (shorter ones are NaN-padded).

Strings are Zarr v3 variable-length UTF-8 (``data_type: string``), read back by xarray as
numpy ``StringDType`` arrays (``ds.status == "ok"`` works).  Floats have fill value NaN;
integers (``attempts``) 0.

Store attributes: ``grid`` (the definition of the sweep that created it), ``grids`` (every
definition added with ``--extend``), ``cube_dims``, ``run_coords``, ``coord_paths``,
``code_version``, ``code_dirty``, ``package_versions``, ``created``, ``host`` and
``history`` (one entry per sweep command run on the store).

Only the client process of a sweep writes (and it holds ``<store>.lock``); any number of
readers may open the store meanwhile.
"""
from __future__ import annotations

import json
import os
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence

import numpy as np
import xarray as xr
import yaml

from .. import record as rrec
from ..config import ConfigError

STORE_FORMAT = 1
RUN = "run"
PENDING = ""
DONE_STATUSES = rrec.STATUSES
SHARED_DIMS = ("fiber", "wavelength")

#: Per-run bookkeeping written by the store: name -> (kind, long_name).
META: Dict[str, tuple] = {
    "label": ("str", "axis overrides of the grid point"),
    "config_yaml": ("str", "resolved configuration of the run (YAML)"),
    "instrument_id": ("str", "identity of the instrument part of the configuration"),
    "reason": ("str", "why the run is not ok (error message); empty when ok"),
    "traceback": ("str", "traceback of a run that raised"),
    "host": ("str", "host that ran it"),
    "worker": ("str", "Dask worker that ran it"),
    "start_time": ("str", "start of the run (ISO 8601, UTC)"),
    "end_time": ("str", "end of the run (ISO 8601, UTC)"),
    "code_version": ("str", "code version of the sweep that stored the run"),
    "record_attrs": ("str", "attributes of the run's record (JSON)"),
    "run_wall_s": ("float", "wall-clock time of the task: process start, calibration and run [s]"),
    "attempts": ("int", "number of times the run was started"),
}
SKELETON = ("label", "config_yaml", "instrument_id")


@contextmanager
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
        warnings.filterwarnings("ignore", message=".*is currently not part in the Zarr format 3.*")
        yield


def _fill(kind: str):
    return {"str": "", "float": np.nan, "int": 0, "bool": False}[kind]


def _kind_of(values: np.ndarray) -> str:
    if values.dtype.kind in "USOT":
        return "str"
    if values.dtype.kind == "b":
        return "bool"
    if values.dtype.kind in "iu":
        return "int"
    return "float"


def _coord_array(values: Sequence[Any]) -> np.ndarray:
    if all(isinstance(v, (bool, np.bool_)) for v in values):
        return np.asarray(values, dtype=bool)
    if all(isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) for v in values):
        return np.asarray(values, dtype=np.int64)
    if all(isinstance(v, (int, float, np.number)) and not isinstance(v, (bool, np.bool_)) for v in values):
        return np.asarray(values, dtype=np.float64)
    return np.asarray([v if isinstance(v, str) else json.dumps(v) if isinstance(v, (list, dict)) else str(v)
                       for v in values], dtype=object)


def _str_list(arr: Any) -> List[str]:
    return [str(x) for x in np.asarray(arr).ravel().tolist()]


_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def config_yaml(cfg: Mapping[str, Any]) -> str:
    """The resolved config as YAML (libyaml when available: ~20x faster than pure Python)."""
    return yaml.dump(dict(cfg), Dumper=_DUMPER, sort_keys=False, default_flow_style=None, width=100)


def load_config_yaml(text: str) -> Dict[str, Any]:
    return yaml.load(str(text), Loader=_LOADER)


def consolidate(path: Path) -> None:
    import zarr

    with _quiet():
        zarr.consolidate_metadata(str(path))


class Store:
    """Read/write access to a results store (the sweep's client is the only writer)."""

    def __init__(self, path: Path, group: Any) -> None:
        self.path = Path(path)
        self.group = group
        self._cache: Optional[Dict[str, Any]] = None

    def arrays(self) -> Dict[str, Any]:
        """name -> zarr array (cached; refreshed after every change of structure)."""
        if self._cache is None:
            self._cache = {name: arr for name, arr in self.group.arrays()}
        return self._cache

    def _changed(self) -> None:
        self._cache = None
        consolidate(self.path)

    # ----------------------------------------------------------------- open / create
    @classmethod
    def exists(cls, path: Path) -> bool:
        return (Path(path) / "zarr.json").exists()

    @classmethod
    def open(cls, path: Path, mode: str = "r+") -> "Store":
        import zarr

        path = Path(path)
        if not cls.exists(path):
            raise FileNotFoundError(f"no results store at {path}")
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
        along another dimension (an interrupted growth) are grown. True if it changed anything."""
        arrays = self.arrays()
        ids = _str_list(arrays[RUN][:])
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
            shape = tuple(n if d == RUN else sizes[d] for d in dims)
            if shape != tuple(arr.shape):
                arr.resize(shape)
                changed = True
        if changed or n != len(ids):
            self._changed()
        return changed or n != len(ids)

    @classmethod
    def create(cls, path: Path, plan: Any, prov: Mapping[str, Any], command: str = "") -> "Store":
        """Create the store with every planned run pending (status empty)."""
        import zarr

        import shutil

        final = Path(path)
        if cls.exists(final) or final.exists():
            raise FileExistsError(f"{final} exists")
        final.parent.mkdir(parents=True, exist_ok=True)
        # Built beside its final name and renamed into place: a killed creation leaves no
        # half-made store (only a stale ``.creating-*`` folder, removed by the next creation,
        # which holds the store's lock).
        for old in final.parent.glob(final.name + ".creating-*"):
            shutil.rmtree(old, ignore_errors=True)
        path = final.with_name(f"{final.name}.creating-{os.getpid()}")
        points = plan.points
        wl = _wavelengths(points)
        n = len(points)
        fc = rrec.fiber_coords()
        coords: Dict[str, Any] = {
            RUN: (RUN, np.asarray([p.run_id for p in points], dtype=object)),
            "fiber": fc["fiber"],
            "fiber_is_central": fc["fiber_is_central"],
            "fiber_angle_deg": fc["fiber_angle_deg"],
            "wavelength": np.asarray(wl, dtype=float),
        }
        for name in plan.coord_names:
            coords[name] = (RUN, _coord_array([p.coords[name] for p in points]))
        data = {
            "label": (RUN, np.asarray([p.label for p in points], dtype=object)),
            "config_yaml": (RUN, np.asarray([config_yaml(p.config) for p in points], dtype=object)),
            "instrument_id": (RUN, np.asarray([p.instrument_id for p in points], dtype=object)),
        }
        ds = xr.Dataset(data, coords=coords)
        for name in ds.coords:
            if name in rrec.COORDS:
                _, units, long_name = rrec.COORDS[name]
                ds[name].attrs.update(units=units, long_name=long_name)
        for name in data:
            ds[name].attrs["long_name"] = META[name][1]
        encoding = {name: {"chunks": (1,)} for name, v in ds.variables.items() if v.dims == (RUN,)}
        with _quiet():
            ds.to_zarr(str(path), mode="w-", encoding=encoding, consolidated=False)
            g = zarr.open_group(str(path), mode="r+", use_consolidated=False)
        store = cls(path, g)
        # Bookkeeping arrays start as fill values (nothing written): status "" = not done.
        store._create("status", (RUN,), (n,), "str",
                      {"long_name": "run status: empty (not done), ok, diverged or failed"})
        for name, (kind, long_name) in META.items():
            if name not in data:
                store._create(name, (RUN,), (n,), kind, {"long_name": long_name})
        definition = plan.definition()
        g.attrs.update({
            "ristretto_store": STORE_FORMAT,
            "title": f"ristretto_grid sweep {plan.grid_name}",
            "grid": definition,
            "grids": [definition],
            "cube_dims": list(plan.cube_dims),
            "run_coords": list(plan.coord_names),
            "coord_paths": dict(plan.coord_names),
            "code_version": prov["code_version"],
            "code_dirty": bool(prov["code_dirty"]),
            "package_versions": dict(prov["package_versions"]),
            "created": prov["time"],
            "host": prov["host"],
            "history": [],
        })
        store._changed()
        os.replace(path, final)
        return cls.open(final)

    # ----------------------------------------------------------------- reading
    @property
    def attrs(self) -> Dict[str, Any]:
        return dict(self.group.attrs)

    def __len__(self) -> int:
        return int(self.group[RUN].shape[0])

    @property
    def run_ids(self) -> List[str]:
        return _str_list(self.group[RUN][:])

    def statuses(self) -> List[str]:
        """Status of every run ("" = not done); an unreadable chunk counts as not done."""
        arr = self.group["status"]
        try:
            return _str_list(arr[:])
        except Exception:   # pragma: no cover - a corrupt chunk (cannot happen with atomic writes)
            out = []
            for i in range(arr.shape[0]):
                try:
                    out.append(str(arr[i]))
                except Exception:
                    out.append(PENDING)
            return out

    def done(self) -> Dict[str, str]:
        """run_id -> status of the runs that are done."""
        return {r: s for r, s in zip(self.run_ids, self.statuses()) if s in DONE_STATUSES}

    def configs(self) -> List[Dict[str, Any]]:
        return [load_config_yaml(s) for s in _str_list(self.group["config_yaml"][:])]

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
                chunks: Optional[tuple] = None, dtype: Any = None) -> Any:
        dt = {"str": str, "float": np.float64, "int": np.int64, "bool": bool}[kind] if dtype is None else dtype
        fill = _fill(kind)
        chunks = chunks or tuple(1 if d == RUN else max(1, s) for d, s in zip(dims, shape))
        at = dict(attrs)
        if kind == "float":
            # NaN as xarray encodes it for zarr v3 (always the 8-byte double, also for float32:
            # xarray's FillValueCoder.decode unpacks '<d' whatever the dtype)
            at["_FillValue"] = "AAAAAAAA+H8="
        with _quiet():
            return self.group.create_array(name, shape=shape, chunks=chunks, dtype=dt, fill_value=fill,
                                           dimension_names=dims, attributes=at)

    def _grow_dim(self, dim: str, size: int) -> None:
        for arr in self.arrays().values():
            dims = self._dims(arr)
            if dim in dims:
                shape = list(arr.shape)
                j = dims.index(dim)
                if shape[j] < size:
                    shape[j] = size
                    arr.resize(tuple(shape))

    def add_points(self, points: Sequence[Any], plan: Any, command: str = "") -> None:
        """Append planned runs (``--extend``): pending, with their coordinates and configs."""
        if not points:
            return
        wl = _wavelengths(points)
        stored_wl = np.asarray(self.group["wavelength"][:], dtype=float)
        if len(wl) != len(stored_wl) or not np.allclose(wl, stored_wl, rtol=1e-9):
            raise ConfigError(f"cannot extend {self.path}: its science wavelengths {stored_wl.tolist()} "
                              f"differ from the new runs' {list(wl)}")
        for name in plan.coord_names:     # refuse before changing anything
            if name in self.group:
                arr = self.group[name]
                if _kind_of(np.asarray(arr[:1])) != "str":
                    try:
                        np.asarray([p.coords[name] for p in points], dtype=arr.dtype)
                    except (TypeError, ValueError) as exc:
                        raise ConfigError(f"cannot extend {self.path}: coordinate {name} changes type") from exc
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
        sl = slice(n_old, n_new)
        self.group["label"][sl] = np.asarray([p.label for p in points], dtype=object)
        self.group["config_yaml"][sl] = np.asarray([config_yaml(p.config) for p in points], dtype=object)
        self.group["instrument_id"][sl] = np.asarray([p.instrument_id for p in points], dtype=object)
        run_coords = list(attrs.get("run_coords", []))
        paths = dict(attrs.get("coord_paths", {}))
        from .expand import coord_value

        for name, path in plan.coord_names.items():
            new_vals = [p.coords[name] for p in points]
            if name in self.group:
                arr = self.group[name]
                kind = _kind_of(np.asarray(arr[:1]))
                if kind == "str":
                    arr[sl] = np.asarray([str(v) for v in new_vals], dtype=object)
                else:
                    try:
                        arr[sl] = np.asarray(new_vals, dtype=arr.dtype)
                    except (TypeError, ValueError) as exc:
                        raise ConfigError(f"cannot extend {self.path}: coordinate {name} changes type") from exc
            else:
                vals = [coord_value(c, path) for c in old_configs] + new_vals
                values = _coord_array(vals)
                kind = _kind_of(values)
                arr = self._create(name, (RUN,), (n_new,), kind, {"long_name": f"config value {path}"})
                arr[:] = values
                run_coords.append(name)
                paths[name] = path
        run = self.group[RUN]
        run.resize((n_new,))
        run[sl] = np.asarray([p.run_id for p in points], dtype=object)
        self._cache = None
        cube_dims = list(attrs.get("cube_dims", []))
        for d in plan.cube_dims:
            if d not in cube_dims:
                cube_dims.append(d)
        grids = list(attrs.get("grids", [attrs.get("grid")]))
        grids.append(plan.definition())
        self.group.attrs.update({"run_coords": run_coords, "coord_paths": paths,
                                 "cube_dims": cube_dims, "grids": grids})
        self._changed()

    def log_command(self, entry: Mapping[str, Any]) -> None:
        hist = list(self.group.attrs.get("history", []))
        hist.append(dict(entry))
        self.group.attrs["history"] = hist
        consolidate(self.path)

    # ----------------------------------------------------------------- writing a run
    def _layout_for(self, record: xr.Dataset) -> Dict[str, tuple]:
        """Store variable name -> (dims without run, values) for a record."""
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

    def _ensure(self, layout: Mapping[str, tuple], record: xr.Dataset) -> None:
        changed = False
        sizes = self.dim_sizes()
        for name, (dims, values, _) in layout.items():
            for d, s in zip(dims, np.shape(values)):
                if d in sizes and sizes[d] < s:
                    self._grow_dim(d, s)
                    sizes[d] = s
                    changed = True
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
            chunks = (1,) + tuple(max(1, s) for s in values.shape)
            clean = {k: v for k, v in attrs.items() if isinstance(v, (str, int, float, bool, list))}
            self._create(name, (RUN,) + dims, shape, kind, clean, chunks=chunks, dtype=dtype)
            changed = True
        for name, var in record.coords.items():   # shared coordinates along fiber/wavelength
            if name in SHARED_DIMS or name in self.arrays() or not var.dims or not set(var.dims) <= set(SHARED_DIMS):
                continue
            values = np.asarray(var.values)
            arr = self._create(name, tuple(var.dims), values.shape, _kind_of(values),
                               {k: v for k, v in var.attrs.items() if isinstance(v, (str, int, float, bool))})
            arr[...] = values
            rc = list(self.group.attrs.get("shared_coords", []))
            self.group.attrs["shared_coords"] = rc + [name]
            changed = True
        if changed:
            self._changed()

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

    def write_run(self, index: int, record: xr.Dataset, meta: Mapping[str, Any]) -> str:
        """Write one run's record and bookkeeping at ``index``; ``status`` last. Returns it."""
        status = str(record["status"].values) if "status" in record else rrec.STATUS_OK
        layout = self._layout_for(record)
        self._ensure(layout, record)
        meta = dict(meta)
        if "reason" in layout:
            meta.setdefault("reason", str(np.asarray(layout.pop("reason")[1])))
        meta.setdefault("record_attrs", json.dumps(_jsonable(record.attrs)))
        skip = set(SKELETON) | {"status", RUN} | set(self._run_coords())
        for name, arr in self.arrays().items():
            dims = self._dims(arr)
            if dims[:1] != (RUN,) or name in skip:
                continue
            if name in META:
                kind = META[name][0]
                v = meta.get(name, _fill(kind))
                if kind == "str":
                    v = "" if v is None else str(v)
                arr[index] = v
                continue
            if name in layout:
                rdims, values, _ = layout[name]
                values = np.asarray(values)
                if rdims != dims[1:] and set(rdims) == set(dims[1:]):
                    values = np.transpose(values, [rdims.index(d) for d in dims[1:]])
                target_shape = tuple(arr.shape[1:])
                is_str = values.dtype.kind in "USOT"
                if is_str:
                    values = np.asarray(_str_list(values), dtype=object).reshape(values.shape)
                if values.shape != target_shape:
                    full = np.full(target_shape, "" if is_str else np.nan, dtype=object if is_str else float)
                    full[tuple(slice(0, s) for s in values.shape)] = values
                    values = full
                arr[index] = values.reshape(()).item() if is_str and values.ndim == 0 else values
            else:
                arr[index] = _fill("str") if arr.dtype.kind in "USOT" else np.nan
        self.arrays()["status"][index] = status
        return status

    def write_status(self, index: int, status: str) -> None:
        self.arrays()["status"][index] = status

    def _wavelength_m(self) -> np.ndarray:
        if getattr(self, "_wl", None) is None:
            self._wl = np.asarray(self.arrays()["wavelength"][:], dtype=float)
        return self._wl

    def _run_coords(self) -> List[str]:
        if getattr(self, "_rc", None) is None or self._cache is None:
            self._rc = list(self.group.attrs.get("run_coords", []))
        return self._rc


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


def _wavelengths(points: Sequence[Any]) -> List[float]:
    wls = {tuple(float(w) for w in p.config["piaan"]["wavelengths_m"]) for p in points}
    if len(wls) != 1:
        raise ConfigError("all runs of a store must share the science wavelengths (piaan.wavelengths_m); "
                          f"this sweep has {len(wls)} different lists")
    return list(next(iter(wls)))


# --------------------------------------------------------------------------- reading
def open_store(path: Any, chunks: Any = None) -> xr.Dataset:
    """Open a results store as an xarray Dataset.

    Data variables are loaded lazily on access (``chunks=None``, fastest for a grid's worth
    of runs); pass ``chunks={}`` for Dask arrays chunked as stored (one run per chunk).

    Run coordinates (swept parameters) are coordinates; a per-run coordinate ``run_time``
    etc. becomes the 1-D coordinate ``time`` when all done runs share it.
    """
    path = Path(path)
    if not Store.exists(path):
        raise FileNotFoundError(f"no results store at {path}")
    with _quiet():
        try:
            ds = xr.open_zarr(str(path), consolidated=True, chunks=chunks)
        except (KeyError, ValueError, FileNotFoundError):
            ds = xr.open_zarr(str(path), consolidated=False, chunks=chunks)
    if "ristretto_store" not in ds.attrs:
        raise ValueError(f"{path} is not a ristretto_grid results store")
    names = [n for n in list(ds.attrs.get("run_coords", [])) + list(ds.attrs.get("shared_coords", []))
             if n in ds.data_vars]
    ds = ds.set_coords(names)
    # Variable-length strings come back as numpy StringDType; hand out plain object arrays
    # of str (what most code expects: .astype(str), pandas, yaml). They are small.
    strs = {n: v for n, v in ds.variables.items() if v.dtype.kind == "T"}
    for n, v in strs.items():
        conv = xr.Variable(v.dims, _col(v.values), v.attrs)
        if n in ds.indexes:
            ds = ds.assign_coords({n: conv})
        elif n in ds.coords:
            ds = ds.assign_coords({n: conv})
        else:
            ds[n] = conv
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
    v = np.asarray(values)
    return np.asarray(_str_list(v), dtype=object).reshape(v.shape) if v.dtype.kind in "OUT" else v


def cube(ds: xr.Dataset, dims: Optional[Iterable[str]] = None) -> xr.Dataset:
    """The store as a cube: one dimension per sweep axis instead of ``run``.

    ``dims`` defaults to the store's ``cube_dims`` (the first key of every sweep axis, e.g.
    condition x airmass x rate_hz x delay_frames for paper60; zipped keys such as ``gain``
    become coordinates on those dimensions).  Combinations the grid does not have are NaN.
    Raises ``ValueError`` when ``dims`` do not identify the runs uniquely.
    """
    import pandas as pd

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


# --------------------------------------------------------------------------- sweep hooks
def stored_attempts(store: Store) -> List[int]:
    """Times each run of ``store`` was started so far, across sweeps (0: never)."""
    return [int(a) for a in np.asarray(store.arrays()["attempts"][:]).reshape(-1)]


def note_attempt(store: Store, index: int, attempts: int) -> None:
    """Record, when run ``index`` starts, that it has now been started ``attempts`` times, so
    that a run computed again after its client was killed counts both starts."""
    store.arrays()["attempts"][index] = int(attempts)
