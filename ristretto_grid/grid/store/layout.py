"""Layout of a results store: dimensions, per-run bookkeeping, chunking, codecs and dtypes.

The names, widths and attributes every array of a store is created with, and the small
conversions between Python values and the stored arrays (fixed-width UTF-8 strings, the
config as YAML, fill values).  See :mod:`ristretto_grid.grid.store` for the format.
"""
from __future__ import annotations

import json
import warnings
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import yaml
import zarr
from zarr.codecs import Crc32cCodec, ZstdCodec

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

#: Attributes of the checksum array (see :mod:`.checksum`).
_CHECKSUM_ATTRS = {"long_name": "digest of the run's stored values (0: none); see ristretto_grid.grid.store"}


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
    """Silence Zarr's warnings about consolidated metadata and types outside the v3 spec."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Cc]onsolidated metadata.*")
        warnings.filterwarnings("ignore", message=".*is currently not part in the Zarr format 3.*")
        warnings.filterwarnings("ignore", message=".*not part of the Zarr format 3.*")
        warnings.filterwarnings("ignore", message=".*does not have a Zarr V3 specification.*")
        yield


class StoreUnreadable(ConfigError):
    """A store a command cannot use at all (e.g. its run identities cannot be read); the
    message names the store and says why."""


def _is_store(path: Any) -> bool:
    """Whether ``path`` holds a Zarr group (the test behind :meth:`Store.exists`)."""
    return (Path(path) / "zarr.json").exists()


#: Most uncompressed bytes of one chunk of a record variable: a large per-run variable (the
#: focal-plane images, ~0.6 MB a run) gets fewer runs per chunk, so that reading one run reads
#: a few MB, not 60.
CHUNK_BYTES_MAX = 4 * 2 ** 20


def run_chunk_for(run_chunk: int, bytes_per_run: int) -> int:
    """Runs per chunk of a record variable of ``bytes_per_run``: ``run_chunk``, or its largest
    divisor whose chunk stays within :data:`CHUNK_BYTES_MAX` (a divisor, so that the shards of
    ``run_shard`` runs, a multiple of ``run_chunk``, hold whole chunks)."""
    if run_chunk * bytes_per_run <= CHUNK_BYTES_MAX:
        return run_chunk
    fit = max(1, CHUNK_BYTES_MAX // max(1, bytes_per_run))
    return max(d for d in range(1, run_chunk + 1) if run_chunk % d == 0 and d <= fit)


#: Record dimensions chunked along themselves (samples per chunk): the telemetry's time axis,
#: which may be long (``record.telemetry``; one run can hold ~10^4 samples).
TIME_CHUNKED_DIMS: Dict[str, int] = {"telemetry_time": 1024}


def record_chunks(run_chunk: int, dims: Sequence[str], shape: Sequence[int], itemsize: int) -> Tuple[int, ...]:
    """Chunk shape of a record variable of ``dims`` (without ``run``) and one run's ``shape``:
    whole along each dimension except those of :data:`TIME_CHUNKED_DIMS` (their fixed chunk,
    so that a longer run added later keeps the same chunking), and along ``run``
    :func:`run_chunk_for` of one chunk's bytes; the chunk shape along ``run`` first."""
    inner = tuple(TIME_CHUNKED_DIMS[d] if d in TIME_CHUNKED_DIMS else max(1, int(s)) for d, s in zip(dims, shape))
    return (run_chunk_for(run_chunk, int(np.prod(inner, dtype=np.int64)) * int(itemsize)),) + inner


def _run_shard(n_runs: int, chunk: int) -> int:
    """Runs per shard: ``n_runs`` rounded up to a chunk, at most :data:`RUN_SHARD_MAX`."""
    return min(max(chunk, -(-n_runs // chunk) * chunk), max(chunk, RUN_SHARD_MAX // chunk * chunk))


def _compressors(store_format: int) -> Dict[str, Any]:
    """Compressors of a store's arrays: zstd and a CRC-32C (format 2), Zarr's default before."""
    if store_format < 2:
        return {}
    return {"compressors": [ZstdCodec(level=ZSTD_LEVEL), Crc32cCodec()]}


def _fill(kind: str):
    return {"str": "", "float": np.nan, "int": 0, "bool": False}[kind]


def _fill_value(arr: Any) -> Any:
    k = arr.dtype.kind
    return np.nan if k == "f" else (False if k == "b" else 0)


def _kind_of(values: np.ndarray) -> str:
    if values.dtype.kind in "USOT":
        return "str"
    if values.dtype.kind == "b":
        return "bool"
    if values.dtype.kind in "iu":
        return "int"
    return "float"


def _coord_array(values: Sequence[Any]) -> np.ndarray:
    """Run coordinate values as one array: bool, int64, float64, else strings (JSON for lists)."""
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


def _width_for(n_bytes: int) -> int:
    """The string width for ``n_bytes``: :data:`STR_MIN_WIDTH` doubled until it fits."""
    w = STR_MIN_WIDTH
    while w < n_bytes:
        w *= 2
    return w


def _width_of(values: Sequence[str]) -> int:
    """The string width that holds every one of ``values`` (UTF-8)."""
    return _width_for(max([len(v.encode("utf-8")) for v in values] + [1]))


def _encode(values: Sequence[str], width: int) -> np.ndarray:
    return np.array([v.encode("utf-8") for v in values], dtype=f"S{width}")


_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def config_yaml(cfg: Mapping[str, Any]) -> str:
    """The resolved config as YAML (libyaml when available: much faster than pure Python)."""
    return yaml.dump(dict(cfg), Dumper=_DUMPER, sort_keys=False, default_flow_style=None, width=100)


def load_config_yaml(text: str) -> Dict[str, Any]:
    return yaml.load(_s(text), Loader=_LOADER)


def consolidate(path: Path) -> None:
    """Rewrite the store's consolidated metadata (what plain xarray reads)."""
    with _quiet():
        zarr.consolidate_metadata(str(path))


def _jsonable(obj: Any) -> Any:
    """``obj`` with numpy values and tuples turned into JSON types (anything else: ``str``)."""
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
    """The science wavelengths [m] the planned ``points`` share (an error if they differ)."""
    wls = {tuple(float(w) for w in p.config["piaan"]["wavelengths_m"]) for p in points}
    if len(wls) != 1:
        raise ConfigError("all runs of a store must share the science wavelengths (piaan.wavelengths_m); "
                          f"this sweep has {len(wls)} different lists")
    return list(next(iter(wls)))
