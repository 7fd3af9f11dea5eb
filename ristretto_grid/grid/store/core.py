"""The results database: one Zarr (format 3) store per sweep, written only by the client.

Layout (store format 2)
-----------------------
Dimensions ``run`` (one per run identity), ``fiber`` (7), ``wavelength`` (the science
wavelengths [m]) and the other dimensions of the record (``time``, ``mode``, ``psf_y``,
``psf_x``; see :mod:`ristretto_grid.record`).

* ``run`` (index coordinate): the run identity, :func:`ristretto_grid.config.run_id`.
* coordinates along ``run``: the swept parameters (``condition``, ``seeing_arcsec``,
  ``wind_mps``, ``airmass``, ``rate_hz``, ``delay_frames``, ``gain``, ``seed``, ``xao``,
  ``fidelity``, ``atmosphere``, ``duration_s``, ``model`` and one per extra axis), written
  when the run is planned, each with CF ``units`` and ``long_name``.  Their names are listed
  in the attribute ``run_coords`` and, with every other coordinate, in the group attribute
  ``coordinates`` (so that plain ``xarray.open_dataset(STORE, engine="zarr")`` makes them
  coordinates).
* ``status`` (string): ``""`` until the run is stored, then ``ok``, ``diverged`` or
  ``failed``.  It is written *after* every other variable of the run, so a run whose
  ``status`` is empty is not done, whatever else its chunks hold, and is recomputed (and
  every one of its variables rewritten) by the next sweep on the store.
* ``checksum`` (uint64): a digest of everything the store wrote for the run (its record,
  bookkeeping and status; see :func:`_digest`), written just before ``status``.
  :meth:`Store.verify` recomputes it: a run whose data were deleted or overwritten is
  *damaged*, reported by ``ristretto-grid status --verify`` and recomputed by the next sweep.
* per-run bookkeeping: ``label`` (the axis overrides of the point), ``config_yaml`` (the
  resolved config, YAML), ``instrument_id``, ``reason`` (why not ok; the error message),
  ``traceback``, ``host``, ``worker``, ``start_time``/``end_time`` (ISO 8601 UTC strings),
  ``run_wall_s`` (wall time of the task, process start and calibration included),
  ``attempts``, ``code_version``, ``record_attrs`` (JSON).
* the record's variables (``rho_star(run, fiber, wavelength)``, ``wfe_nm_t(run, time)``,
  ...), created when the first record that has them arrives.  NaN where a run has none.
  A record's coordinate along ``time``/``mode``/``psf_*`` is stored per run as
  ``run_time(run, time)`` etc. and as the 1-D coordinate ``time`` (when every stored run
  agrees; else ``time`` is the sample index and its ``long_name`` says so).
  :func:`open_store` turns ``run_time`` into the 1-D coordinate when all done runs agree
  (else keeps the 2-D one).  A record longer along such a dimension than the store grows it
  (shorter ones are NaN-padded).

Strings are fixed-width UTF-8 bytes (Zarr ``null_terminated_bytes``, attribute
``_Encoding: utf-8``), which xarray decodes to ``object`` arrays of ``str``: plain xarray
filters (``ds.where(ds.status == "ok", drop=True)``) and groups (``groupby("condition")``)
them.  A value longer than its array's width widens the array (doubling; the array is
rewritten beside the store and swapped in with two renames that :meth:`Store.repair`
completes or undoes).  Floats have fill value NaN; integers 0.

Files: sharding, and why a crash loses no stored run
----------------------------------------------------
Every array along ``run`` is chunked ``run_chunk`` runs (default 100) along ``run`` and
whole along its other dimensions, and the chunks are grouped into Zarr v3 *shards* of
``run_shard`` runs (the number of planned runs rounded up to a chunk, at most 10,000): a
store has one file per variable up to 10,000 runs (+1 per 10,000 runs more), whatever the
number of runs.  Chunks are zstd-compressed and end with a CRC-32C (``crc32c`` codec; the
shard index has its own), so a flipped byte is an error on read, never a wrong number.

Zarr rewrites a whole shard when one of its chunks changes.  Each shard (like every other
file of the store) is written to a temporary file and renamed over the old one (Zarr's
``LocalStore``: ``tmp.replace(path)``, atomic on POSIX), so a reader or a writer killed at
any moment sees either the old shard or the new one, never a torn one: a crash while
rewriting a shard cannot damage the other runs it holds.  The client writes finished runs
in *batches* (:meth:`Store.write_runs`: one shard rewrite per variable per batch instead
of per run, which is what keeps the client's time per run low at 10,000 runs), in this
order: every data and bookkeeping array, then ``checksum``, then ``status``.  Killed
between two of these, the runs of the batch have an empty ``status`` (not done, recomputed
by the next sweep); the runs stored before are in the old shards and untouched.  Runs that
finished but were not yet written (at most one batch: 64 runs, or those of the last second)
are recomputed.  Resume stays run by run: the status of each run decides.

Store attributes: ``grid`` (the definition of the sweep that created it), ``grids`` (every
definition added with ``--extend``), ``cube_dims``, ``run_coords``, ``coord_paths``,
``code_version``, ``code_dirty``, ``package_versions``, ``threadpools`` (BLAS/LAPACK/OpenMP
builds and thread counts of the creating client, see :mod:`.provenance`), ``created``,
``host``, ``run_chunk``, ``run_shard`` and ``history`` (one entry per sweep command run on
the store, with its client's and workers' thread pools).

Stores of format 1 (variable-length strings, one chunk per run and variable, no checksum;
e.g. ``results/baselines/nightly.zarr``) are read by :func:`open_store` as before, and a
sweep resumes them in their own layout; :func:`migrate` rewrites one as format 2.

Only the client process of a sweep writes (and it holds ``<store>.lock``); any number of
readers may open the store meanwhile.
"""
from __future__ import annotations

import json
import os
import shutil
import warnings
import zlib
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import xarray as xr
import yaml

from ... import record as rrec
from ...config import ConfigError

STORE_FORMAT = 2
RUN = "run"
PENDING = ""
DONE_STATUSES = rrec.STATUSES
SHARED_DIMS = ("fiber", "wavelength")
#: Runs per chunk along ``run`` (the unit of a checksum error and of a rewrite).
RUN_CHUNK = 100
#: Most runs per shard file along ``run``.
RUN_SHARD_MAX = 10_000
CHECKSUM = "checksum"
STR_MIN_WIDTH = 8        # never S1: xarray would read a 1-byte string array as characters
ZSTD_LEVEL = 3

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
#: Initial widths [bytes] of the bookkeeping strings (an array widens when a value is longer).
META_WIDTH = {"reason": 128, "traceback": 64, "host": 64, "worker": 64, "start_time": 32,
              "end_time": 32, "code_version": 64, "record_attrs": 128, "status": 8}

#: CF attributes of the standard run coordinates: name -> (units or None for strings, long_name).
RUN_COORD_ATTRS: Dict[str, Tuple[Optional[str], str]] = {
    "condition": (None, "turbulence condition (percentile of the Paranal seeing distribution)"),
    "seeing_arcsec": ("arcsec", "seeing FWHM at 500 nm at zenith"),
    "wind_mps": ("m s-1", "effective wind speed of the turbulence"),
    "airmass": ("1", "airmass of the observation"),
    "rate_hz": ("Hz", "XAO loop frame rate"),
    "delay_frames": ("1", "XAO loop delay in frames"),
    "gain": ("1", "XAO integrator gain"),
    "seed": ("1", "random seed of the run"),
    "xao": (None, "XAO system preset"),
    "fidelity": (None, "simulation fidelity preset"),
    "atmosphere": (None, "atmosphere model preset"),
    "duration_s": ("s", "simulated duration of the run"),
    "model": (None, "simulation model"),
}
_SUFFIX_UNITS = (("_arcsec", "arcsec"), ("_mps", "m s-1"), ("_hz", "Hz"), ("_nm", "nm"),
                 ("_deg", "degree"), ("_rad", "rad"), ("_ms", "ms"), ("_s", "s"), ("_m", "m"))


def coord_attrs(name: str, path: str, kind: str) -> Dict[str, str]:
    """CF ``units`` / ``long_name`` of a run coordinate (units from the name's suffix for
    an extra axis, ``1`` for other numbers; none for strings)."""
    if name in RUN_COORD_ATTRS:
        units, long_name = RUN_COORD_ATTRS[name]
    else:
        long_name = f"configuration value {path}"
        units = next((u for suf, u in _SUFFIX_UNITS if name.endswith(suf)), "1")
    out = {"long_name": long_name}
    if kind != "str" and units is not None:
        out["units"] = units
    return out


# Fixed-width byte strings (``null_terminated_bytes``) are a Zarr-Python data type without a
# Zarr v3 specification yet; Zarr warns each time it writes their metadata. Readers of this
# store are Zarr-Python (xarray's zarr engine), which reads them; the warning says nothing new.
warnings.filterwarnings("ignore", message=r"The data type \(NullTerminatedBytes.*does not have a Zarr V3 specification")


@contextmanager
def _quiet():
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
        warnings.filterwarnings("ignore", message=".*is currently not part in the Zarr format 3.*")
        warnings.filterwarnings("ignore", message=".*not part of the Zarr format 3.*")
        warnings.filterwarnings("ignore", message=".*does not have a Zarr V3 specification.*")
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


def _s(x: Any) -> str:
    return x.decode("utf-8", "replace") if isinstance(x, bytes) else str(x)


def _str_list(arr: Any) -> List[str]:
    """Values as a list of ``str`` (bytes decoded as UTF-8)."""
    return [_s(x) for x in np.asarray(arr).ravel().tolist()]


_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def config_yaml(cfg: Mapping[str, Any]) -> str:
    """The resolved config as YAML (libyaml when available: ~20x faster than pure Python)."""
    return yaml.dump(dict(cfg), Dumper=_DUMPER, sort_keys=False, default_flow_style=None, width=100)


def load_config_yaml(text: str) -> Dict[str, Any]:
    return yaml.load(_s(text), Loader=_LOADER)


def consolidate(path: Path) -> None:
    import zarr

    with _quiet():
        zarr.consolidate_metadata(str(path))


def _width_for(n_bytes: int) -> int:
    w = STR_MIN_WIDTH
    while w < n_bytes:
        w *= 2
    return w


def _encode(values: Sequence[str], width: int) -> np.ndarray:
    return np.array([v.encode("utf-8") for v in values], dtype=f"S{width}")


# --------------------------------------------------------------------------- checksums
_M1, _M2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser, element-wise on uint64 (wraps modulo 2**64)."""
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


def _salt(name: str) -> np.uint64:
    return np.uint64(zlib.crc32(name.encode()) * 0x9E3779B97F4A7C15 % 2 ** 64)


def _digest(name: str, rows: Any) -> np.ndarray:
    """Per-run digest (uint64, one per row) of one variable's rows.

    The sum over the run's elements that are not the fill value (NaN, 0, "") of a mixed
    hash of the element's bits: growing a dimension (NaN padding) or creating a variable
    after the run was written (fill) leaves it unchanged; deleting a chunk (fill) or
    changing a value changes it.  Order-independent within a run (a permutation of one
    run's values would go unnoticed; a damaged file does not do that).
    """
    salt = _salt(name)
    with np.errstate(over="ignore"):
        if isinstance(rows, list) or np.asarray(rows).dtype.kind in "SOUT":
            arr = np.asarray(rows, dtype=object)
            n = arr.shape[0] if arr.ndim else 1
            vals = _str_list(arr)
            h = np.array([zlib.crc32(v.encode("utf-8")) + 1 if v else 0 for v in vals],
                         dtype=np.uint64).reshape(n, -1)
            return np.where(h != 0, _mix(h + salt), np.uint64(0)).sum(axis=1, dtype=np.uint64)
        a = np.ascontiguousarray(rows)
        n = a.shape[0]
        a = a.reshape(n, -1)
        if a.dtype.kind == "f":
            keep = ~np.isnan(a)
            bits = a.view(np.uint64 if a.dtype.itemsize == 8 else np.uint32).astype(np.uint64)
        elif a.dtype.kind == "b":
            keep = a
            bits = a.astype(np.uint64)
        else:
            keep = a != 0
            bits = a.astype(np.int64).view(np.uint64)
        return np.where(keep, _mix(bits + salt), np.uint64(0)).sum(axis=1, dtype=np.uint64)


def _finish(total: np.ndarray) -> np.ndarray:
    with np.errstate(over="ignore"):
        return _mix(total + np.uint64(0x632BE59BD9B4E019)) | np.uint64(1)   # never 0 (= no checksum)


@dataclass
class Verification:
    """What :meth:`Store.verify` found: ``damaged`` maps a run index to why."""
    checked: int = 0
    unverified: int = 0
    damaged: Dict[int, str] = field(default_factory=dict)


class Store:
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
        along another dimension (an interrupted growth) are grown. True if it changed anything."""
        for dirpath, _, files in os.walk(self.path):   # temporary files of killed writes
            for f in files:
                if f.endswith(".partial"):
                    try:
                        os.unlink(os.path.join(dirpath, f))
                    except OSError:
                        pass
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
            if not dims:
                continue
            shape = tuple(n if d == RUN else sizes[d] for d in dims)
            if shape != tuple(arr.shape):
                arr.resize(shape)
                changed = True
        if changed or n != len(ids):
            self._changed()
        return changed or n != len(ids)

    @classmethod
    def create(cls, path: Path, plan: Any, prov: Mapping[str, Any], command: str = "",
               run_chunk: Optional[int] = None) -> "Store":
        """Create the store with every planned run pending (status empty).

        ``run_chunk``: runs per chunk along ``run`` (default :data:`RUN_CHUNK`)."""
        import zarr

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
        chunk = int(run_chunk or RUN_CHUNK)
        shard = min(max(chunk, -(-n // chunk) * chunk), max(chunk, RUN_SHARD_MAX // chunk * chunk))
        with _quiet():
            g = zarr.open_group(str(path), mode="w-", zarr_format=3)
        g.attrs.update({"ristretto_store": STORE_FORMAT, "run_chunk": chunk, "run_shard": shard})
        store = cls(path, g)
        fc = rrec.fiber_coords()
        _, u, ln = rrec.COORDS["fiber"]
        store._create("fiber", ("fiber",), (rrec.N_FIBERS,), "int", {"units": u, "long_name": ln})[:] = fc["fiber"]
        for name in ("fiber_is_central", "fiber_angle_deg"):
            _, u, ln = rrec.COORDS[name]
            vals = np.asarray(fc[name][1])
            store._create(name, ("fiber",), vals.shape, _kind_of(vals), {"units": u, "long_name": ln})[:] = vals
        _, u, ln = rrec.COORDS["wavelength"]
        store._create("wavelength", ("wavelength",), (len(wl),), "float", {"units": u, "long_name": ln})[:] = wl
        store._write_new(RUN, [p.run_id for p in points], "str", {"long_name": "run identity (hash of the resolved physics configuration)"})
        for name, cpath in plan.coord_names.items():
            values = _coord_array([p.coords[name] for p in points])
            kind = _kind_of(values)
            store._write_new(name, values, kind, coord_attrs(name, cpath, kind))
        store._write_new("label", [p.label for p in points], "str", {"long_name": META["label"][1]})
        store._write_new("config_yaml", [config_yaml(p.config) for p in points], "str",
                         {"long_name": META["config_yaml"][1]})
        store._write_new("instrument_id", [p.instrument_id for p in points], "str",
                         {"long_name": META["instrument_id"][1]})
        # Bookkeeping arrays start as fill values (nothing written): status "" = not done.
        store._create("status", (RUN,), (n,), "str",
                      {"long_name": "run status: empty (not done), ok, diverged or failed"})
        store._create(CHECKSUM, (RUN,), (n,), "int",
                      {"long_name": "digest of the run's stored values (0: none); see ristretto_grid.grid.store"},
                      dtype=np.uint64)
        for name, (kind, long_name) in META.items():
            if name not in SKELETON:
                store._create(name, (RUN,), (n,), kind, {"long_name": long_name})
        definition = plan.definition()
        g.attrs.update({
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
        })
        store._set_coordinates_attr()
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

    def strings(self, name: str) -> List[str]:
        """A string variable along ``run`` as a list of ``str``."""
        return _str_list(self.group[name][:])

    def statuses(self) -> List[str]:
        """Status of every run ("" = not done); an unreadable chunk counts as not done."""
        values, bad = self._read_rows(self.arrays()["status"])
        out = _str_list(values)
        return [PENDING if b else s for s, b in zip(out, bad)]

    def done(self) -> Dict[str, str]:
        """run_id -> status of the runs that are done."""
        return {r: s for r, s in zip(self.run_ids, self.statuses()) if s in DONE_STATUSES}

    def configs(self) -> List[Dict[str, Any]]:
        return [load_config_yaml(s) for s in self.strings("config_yaml")]

    def _dims(self, arr: Any) -> tuple:
        return tuple(arr.metadata.dimension_names or ())

    def dim_sizes(self) -> Dict[str, int]:
        sizes: Dict[str, int] = {}
        for arr in self.arrays().values():
            for d, s in zip(self._dims(arr), arr.shape):
                sizes[d] = max(sizes.get(d, 0), s)
        return sizes

    def _read_rows(self, arr: Any) -> Tuple[np.ndarray, np.ndarray]:
        """(values, damaged) of an array along run: a chunk that cannot be read (checksum
        error, truncated shard) gives fill values and ``damaged`` True for its runs."""
        n = arr.shape[0]
        try:
            with _quiet():
                return arr[...], np.zeros(n, dtype=bool)
        except Exception:
            pass
        step = max(1, int(arr.chunks[0]))
        is_str = arr.dtype.kind in "SOUT"
        out = np.empty(arr.shape, dtype=object if is_str else arr.dtype)
        bad = np.zeros(n, dtype=bool)
        for lo in range(0, n, step):
            hi = min(n, lo + step)
            try:
                with _quiet():
                    v = arr[lo:hi]
                out[lo:hi] = np.asarray(_str_list(v), dtype=object).reshape(v.shape) if is_str else v
            except Exception:
                out[lo:hi] = "" if is_str else (np.nan if arr.dtype.kind == "f" else 0)
                bad[lo:hi] = True
        return out, bad

    # ----------------------------------------------------------------- integrity
    def _written_names(self) -> List[str]:
        """Arrays along run that :meth:`write_runs` writes (and the checksum covers)."""
        skip = set(SKELETON) | {RUN, CHECKSUM} | set(self._run_coords())
        return sorted(n for n, a in self.arrays().items() if self._dims(a)[:1] == (RUN,) and n not in skip)

    def verify(self) -> Verification:
        """Recompute every done run's checksum; the runs that fail (or whose chunks cannot
        be read) are ``damaged``. Runs of a format-1 store (no checksums) are unverified."""
        arrays = self.arrays()
        n = len(self)
        status = np.asarray(self.statuses(), dtype=object)
        done = np.isin(status, list(DONE_STATUSES))
        res = Verification()
        if CHECKSUM not in arrays:
            res.unverified = int(done.sum())
            return res
        stored, bad_ck = self._read_rows(arrays[CHECKSUM])
        stored = np.asarray(stored, dtype=np.uint64)
        total = np.zeros(n, dtype=np.uint64)
        why: Dict[int, str] = {}
        with np.errstate(over="ignore"):
            for name in self._written_names():
                values, bad = self._read_rows(arrays[name])
                if name == "status":
                    values = np.asarray(status, dtype=object)
                for i in np.flatnonzero(bad & done):
                    why.setdefault(int(i), f"unreadable chunk of {name} (checksum error or damaged file)")
                total += _digest(name, values[:n])
        expect = _finish(total)
        for i in np.flatnonzero(done):
            i = int(i)
            if i in why:
                continue
            if bad_ck[i]:
                why[i] = "unreadable chunk of checksum"
            elif stored[i] == 0:
                if self.format >= 2:
                    why[i] = "no checksum stored (its chunk was lost)"
                else:
                    res.unverified += 1
            elif stored[i] != expect[i]:
                why[i] = "stored values differ from their checksum (deleted or overwritten data)"
        res.damaged = dict(sorted(why.items()))
        res.checked = int(done.sum()) - res.unverified
        return res

    def invalidate(self, indices: Iterable[int]) -> None:
        """Mark runs not done (their status emptied): the next sweep recomputes them."""
        idx = sorted(set(int(i) for i in indices))
        if idx:
            self._write_rows("status", idx, [""] * len(idx))

    # ----------------------------------------------------------------- structure
    def _codecs(self) -> Dict[str, Any]:
        from zarr.codecs import Crc32cCodec, ZstdCodec

        if self.format < 2:
            return {}
        return {"compressors": [ZstdCodec(level=ZSTD_LEVEL), Crc32cCodec()]}

    def _create(self, name: str, dims: tuple, shape: tuple, kind: str, attrs: Mapping[str, Any],
                chunks: Optional[tuple] = None, dtype: Any = None, width: Optional[int] = None) -> Any:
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
                                           **self._codecs())

    def _write_new(self, name: str, values: Any, kind: str, attrs: Mapping[str, Any]) -> Any:
        """Create a 1-D array along run holding ``values``."""
        n = len(values)
        if kind == "str":
            vals = [str(v) for v in values]
            width = _width_for(max([len(v.encode("utf-8")) for v in vals] + [1]))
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
        import zarr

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
                                        **self._codecs())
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
                if arr.dtype.kind not in "SOUT":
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
        idx = list(range(n_old, n_new))
        self._write_rows("label", idx, [p.label for p in points])
        self._write_rows("config_yaml", idx, [config_yaml(p.config) for p in points])
        self._write_rows("instrument_id", idx, [p.instrument_id for p in points])
        run_coords = list(attrs.get("run_coords", []))
        paths = dict(attrs.get("coord_paths", {}))
        from ..expand import coord_value

        for name, cpath in plan.coord_names.items():
            new_vals = [p.coords[name] for p in points]
            if name in self.group:
                arr = self.arrays()[name]
                if arr.dtype.kind in "SOUT":
                    self._write_rows(name, idx, [str(v) for v in new_vals])
                else:
                    arr[n_old:n_new] = np.asarray(new_vals, dtype=arr.dtype)
            else:
                vals = [coord_value(c, cpath) for c in old_configs] + new_vals
                values = _coord_array(vals)
                kind = _kind_of(values)
                self._write_new(name, values, kind, coord_attrs(name, cpath, kind))
                self._cache = None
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

    def log_command(self, entry: Mapping[str, Any]) -> None:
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

    # ----------------------------------------------------------------- writing runs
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
            along = self.run_chunk if self.format >= 2 else 1
            chunks = (along,) + tuple(max(1, s) for s in values.shape)
            clean = {k: v for k, v in attrs.items() if isinstance(v, (str, int, float, bool, list))}
            self._create(name, (RUN,) + dims, shape, kind, clean, chunks=chunks, dtype=dtype)
            changed = True
        for name, var in record.coords.items():   # shared coordinates along fiber/wavelength
            if name in SHARED_DIMS or name in self.arrays() or not var.dims or not set(var.dims) <= set(SHARED_DIMS):
                continue
            values = np.asarray(var.values)
            kind = _kind_of(values)
            at = {k: v for k, v in var.attrs.items() if isinstance(v, (str, int, float, bool))}
            if kind == "str":
                vals = _str_list(values)
                width = _width_for(max([len(v.encode()) for v in vals] + [1]))
                arr = self._create(name, tuple(var.dims), values.shape, kind, at, width=width)
                arr[...] = _encode(vals, width).reshape(values.shape) if self.format >= 2 else values
            else:
                arr = self._create(name, tuple(var.dims), values.shape, kind, at)
                arr[...] = values
            rc = list(self.group.attrs.get("shared_coords", []))
            self.group.attrs["shared_coords"] = rc + [name]
            changed = True
        if changed:
            self._cache = None
            self._set_coordinates_attr()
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
        return self.write_runs([(index, record, meta)])[0]

    def _prepare(self, record: xr.Dataset, meta: Mapping[str, Any]) -> tuple:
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

    def write_runs(self, items: Sequence[Tuple[int, xr.Dataset, Mapping[str, Any]]]) -> List[str]:
        """Write a batch of runs ``(index, record, meta)``: every variable of the batch
        (one shard rewrite per variable), then their checksums, then their statuses.
        Returns the statuses, in the order of ``items``.

        A record the store cannot hold (a ``ValueError`` and the like while laying it out)
        is stored ``failed`` with the reason; an ``OSError`` (a full disk, a read-only file
        system) propagates, and the runs of the batch stay not done."""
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
        idx = sorted(prepared)
        if not idx:
            return []
        arrays = self.arrays()
        rows_by_name: Dict[str, Any] = {}
        statuses = [prepared[i][0] for i in idx]
        for name in self._written_names():
            if name == "status":
                continue
            arr = arrays[name]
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
            rows_by_name[name] = rows
        self._update_dim_coords(idx, prepared)
        # checksums of exactly what is written (status included)
        total = np.zeros(len(idx), dtype=np.uint64)
        with np.errstate(over="ignore"):
            for name, rows in rows_by_name.items():
                total += _digest(name, rows)
            total += _digest("status", list(statuses))
        for name, rows in rows_by_name.items():
            self._write_rows(name, idx, rows)
        if CHECKSUM in arrays:
            self._write_rows(CHECKSUM, idx, _finish(total))
        self._write_rows("status", idx, statuses)
        by_index = dict(zip(idx, statuses))
        return [by_index[i] for i in order]

    def write_status(self, index: int, status: str) -> None:
        self._write_rows("status", [int(index)], [status])

    def _write_rows(self, name: str, idx: Sequence[int], rows: Any) -> None:
        """Write rows at the (sorted, unique) run indices ``idx``, one block per contiguous
        range; strings widen their array first when needed."""
        arr = self.arrays()[name]
        if arr.dtype.kind in "SOUT":
            obj = np.asarray(rows, dtype=object)
            if obj.ndim == 0:
                obj = obj.reshape(1)
            vals = _str_list(obj)
            if arr.dtype.kind == "S":
                need = max(len(v.encode("utf-8")) for v in vals)
                if need > arr.dtype.itemsize:
                    arr = self._widen(name, need)
                data: Any = _encode(vals, arr.dtype.itemsize).reshape(obj.shape)
            else:
                data = np.asarray(vals, dtype=object).reshape(obj.shape)
        else:
            data = np.asarray(rows, dtype=arr.dtype)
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
        if values.dtype.kind not in "fiu":
            return
        arrays = self.arrays()
        size = self.dim_sizes().get(dim, len(values))
        state = self._dim_state()
        if dim not in arrays or dim not in state:
            if dim in arrays:
                del self.group[dim]
                self._cache = None
            at = {k: v for k, v in attrs.items() if isinstance(v, (str, int, float, bool))}
            at["long_name"] = str(at.get("long_name", dim)).replace(" (per run)", "")
            kind = "int" if values.dtype.kind in "iu" else "float"
            arr = self._create(dim, (dim,), (size,), kind, at)
            full = np.full(size, _fill_value(arr), dtype=arr.dtype)
            full[: len(values)] = values
            arr[:] = full
            state[dim] = {"mode": "common", "n": len(values), "values": np.asarray(values)}
            self._save_dim_state()
            self._changed()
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
            # runs disagree: the coordinate becomes the sample index
            del self.group[dim]
            self._cache = None
            arr = self._create(dim, (dim,), (size,), "int",
                               {"units": "1", "long_name": f"sample index along {dim} (runs differ: see run_{dim})"})
            arr[:] = np.arange(size)
            state[dim] = {"mode": "index", "n": size}
            self._save_dim_state()
            self._changed()
            return
        if size > st["n"]:                          # the index of a grown dimension
            arr[:] = np.arange(arr.shape[0])
            st["n"] = arr.shape[0]
            self._save_dim_state()

    def _wavelength_m(self) -> np.ndarray:
        if getattr(self, "_wl", None) is None:
            self._wl = np.asarray(self.arrays()["wavelength"][:], dtype=float)
        return self._wl

    def _run_coords(self) -> List[str]:
        if getattr(self, "_rc", None) is None or self._cache is None:
            self._rc = list(self.group.attrs.get("run_coords", []))
        return self._rc


def _fill_value(arr: Any) -> Any:
    k = arr.dtype.kind
    return np.nan if k == "f" else (False if k == "b" else 0)


def _ranges(idx: Sequence[int]) -> List[Tuple[int, int]]:
    out: List[Tuple[int, int]] = []
    for i in idx:
        if out and out[-1][1] == i:
            out[-1] = (out[-1][0], i + 1)
        else:
            out.append((i, i + 1))
    return out


def _finish_swaps(path: Path) -> None:
    """Complete or undo the array swaps of :meth:`Store._widen` a killed writer left."""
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


def migrate(src: Any, dst: Any) -> Path:
    """Rewrite the store ``src`` (any format, e.g. format 1) as a format-2 store at ``dst``
    (sharded, fixed-width strings, checksums computed from the stored values, the 1-D
    coordinates of the record dimensions). Built beside ``dst`` and renamed into place;
    returns ``dst``.  ``src`` is not changed."""
    import zarr

    old = Store.open(src, mode="r")
    dst = Path(dst)
    if dst.exists():
        raise FileExistsError(f"{dst} exists")
    tmp = dst.with_name(f"{dst.name}.creating-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    n = len(old)
    chunk = RUN_CHUNK
    shard = min(max(chunk, -(-n // chunk) * chunk), RUN_SHARD_MAX // chunk * chunk)
    with _quiet():
        g = zarr.open_group(str(tmp), mode="w-", zarr_format=3)
    attrs = {k: v for k, v in old.attrs.items() if k not in ("coordinates", "dim_coords")}
    attrs.update({"ristretto_store": STORE_FORMAT, "run_chunk": chunk, "run_shard": shard,
                  "migrated_from": {"path": str(Path(src).resolve()), "format": old.format}})
    g.attrs.update(attrs)
    new = Store(tmp, g)
    for name, arr in old.arrays().items():
        dims = old._dims(arr)
        values, _ = old._read_rows(arr) if dims[:1] == (RUN,) else (arr[...], None)
        at = {k: v for k, v in dict(arr.attrs).items() if k not in ("_Encoding", "_FillValue")}
        if values.dtype.kind in "SOUT":
            vals = _str_list(values)
            width = _width_for(max([len(v.encode("utf-8")) for v in vals] + [1]))
            a = new._create(name, dims, values.shape, "str", at, width=width)
            a[...] = _encode(vals, width).reshape(values.shape)
        else:
            kind = _kind_of(values)
            a = new._create(name, dims, values.shape, kind, at, dtype=values.dtype)
            a[...] = values
    new._cache = None
    arrays = new.arrays()
    status = np.asarray(_str_list(arrays["status"][:]), dtype=object)
    done = np.isin(status, list(DONE_STATUSES))
    if CHECKSUM not in arrays:
        new._create(CHECKSUM, (RUN,), (n,), "int",
                    {"long_name": "digest of the run's stored values (0: none); see ristretto_grid.grid.store"},
                    dtype=np.uint64)
        new._cache = None
    total = np.zeros(n, dtype=np.uint64)
    with np.errstate(over="ignore"):
        for name in new._written_names():
            total += _digest(name, new.arrays()[name][...])
    new.arrays()[CHECKSUM][:] = np.where(done, _finish(total), np.uint64(0))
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
    new._cache = None
    new._set_coordinates_attr()
    new._changed()
    os.replace(tmp, dst)
    return dst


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
