"""Expanding a sweep: a grid file plus command-line overrides -> validated, unique run points.

A grid (``conf/grid/*.yaml``, schema :class:`ristretto_grid.config.GridConfig`) lists
``axes``: the sweep is the Cartesian product over the entries of that list, and the keys
of one entry are zipped (stepped together), e.g. paper60's ``(xao.delay_frames, xao.gain)``.
``overrides`` apply to every point.

Command-line overrides are parsed with Hydra's own override parser:

* a sweep override (``seed=1,2,3``, ``xao=goal,baseline``, ``seed=range(1,4)``,
  ``xao=glob(*)``) adds an axis, or replaces the grid's axis of that key in place;
* a plain override (``fidelity=paper``, ``airmass=2.0``) applies to every point and pins
  a grid axis of the same key;
* ``grid=``, ``cluster...`` and ``store=`` are execution settings (not swept, not physics).

Every point is composed and validated on the client (``ristretto_grid.config``), so a
misspelled key or an unphysical value fails before any worker starts.  Composition is
batched: one Hydra composition per distinct set of config-group choices, then the point's
value overrides are applied to a copy of that typed config exactly as Hydra applies them
(``OmegaConf.update(cfg, key, value, merge=True)``), and validated; any failure falls back
to a full :func:`ristretto_grid.config.compose` of the point, whose message is reported.

Each point carries coordinates (name -> value) that become the store's coordinates along
``run``: the standard ones (:data:`STANDARD_COORDS`) for every point, plus one for every
axis key and every other scalar config value that varies across the points.
"""
from __future__ import annotations

import copy
import itertools
import json
import logging
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

from omegaconf import DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .. import config as rconfig
from ..config import ConfigError, flatten

_log = logging.getLogger(__name__)

#: Top-level keys that are execution settings (not physics, never swept).
EXECUTION_PREFIXES = tuple(rconfig.EXECUTION_KEYS)

#: Coordinates every run has: name -> dotted path in the resolved config.
STANDARD_COORDS: Dict[str, str] = {
    "condition": "condition.name",
    "seeing_arcsec": "condition.seeing_arcsec",
    "wind_mps": "condition.wind_mps",
    "airmass": "airmass",
    "rate_hz": "xao.rate_hz",
    "delay_frames": "xao.delay_frames",
    "gain": "xao.gain",
    "seed": "seed",
    "xao": "xao.name",
    "fidelity": "fidelity.name",
    "atmosphere": "atmosphere.name",
    "duration_s": "duration_s",        # effective duration (the fidelity's when null)
    "model": "model",
}
_PATH_TO_COORD = {v: k for k, v in STANDARD_COORDS.items()}


# --------------------------------------------------------------------------- data
@dataclass(frozen=True)
class Axis:
    """One sweep axis: ``keys`` stepped together through ``steps`` (override value strings)."""
    keys: Tuple[str, ...]
    steps: Tuple[Tuple[str, ...], ...]
    source: str = "grid"            # "grid" or "command line"

    def __len__(self) -> int:
        return len(self.steps)

    def as_dict(self) -> Dict[str, List[str]]:
        return {k: [s[i] for s in self.steps] for i, k in enumerate(self.keys)}

    def overrides(self, step: int) -> List[str]:
        return [f"{k}={v}" for k, v in zip(self.keys, self.steps[step])]


@dataclass
class Point:
    """One run of a sweep: its overrides, resolved plain config and identity."""
    overrides: List[str]
    config: Dict[str, Any]
    run_id: str
    instrument_id: str
    coords: Dict[str, Any] = field(default_factory=dict)
    label: str = ""                 # the axis overrides of this point, for messages


@dataclass
class Plan:
    """The expanded sweep: unique points in grid order plus what defines the grid."""
    grid_name: str
    axes: List[Axis]
    fixed: List[str]                # physics overrides applied to every point
    execution: List[str]            # execution overrides (grid/cluster/store)
    points: List[Point]
    duplicates: int
    base: Dict[str, Any]            # plain config of the execution settings (grid, cluster, store)
    coord_names: Dict[str, str]     # coordinate name -> dotted config path
    cube_dims: List[str]
    cluster_config: rconfig.ClusterConfig   # base["cluster"] normalised once: what the sweep reads

    @property
    def cluster(self) -> Dict[str, Any]:
        """The plain cluster block (as composed; the sweep reads :attr:`cluster_config`)."""
        return self.base["cluster"]

    @property
    def store(self) -> Optional[str]:
        return self.base["store"]

    def definition(self) -> Dict[str, Any]:
        """What the store records as the grid (and compares on resume)."""
        return {
            "name": self.grid_name,
            "axes": [ax.as_dict() for ax in self.axes],
            "overrides": list(self.fixed),
        }


# --------------------------------------------------------------------------- parsing
def _parser():
    # local: Hydra's override parser loads only when overrides are parsed (the CLI imports this package at start)
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create()


def parse_overrides(overrides: Sequence[str]) -> list:
    """Hydra ``Override`` objects of command-line strings (ConfigError on a syntax error)."""
    from hydra.errors import HydraException  # local: Hydra, as above

    try:
        return _parser().parse_overrides(overrides=list(overrides))
    except HydraException as exc:
        raise ConfigError(f"bad override: {rconfig._short(exc, overrides)}") from exc


def _value_str(value: Any) -> str:
    """Hydra override text of a YAML value (strings escaped, lists bracketed).

    The one use of a private Hydra function (``Override._get_value_element_as_str``, the
    inverse of Hydra's own override parser); ``tests/test_grid.py::test_value_str_round_trips``
    pins what it returns and that Hydra parses it back to the same value."""
    from hydra.core.override_parser.types import Override  # local: Hydra, as above

    return Override._get_value_element_as_str(value)


def _is_execution(key: str) -> bool:
    return any(key == p or key.startswith(p + ".") for p in EXECUTION_PREFIXES)


def _group_names() -> List[str]:
    root = rconfig.conf_dir()
    return sorted(p.name for p in root.iterdir() if p.is_dir())


def _group_options(group: str) -> List[str]:
    return sorted(p.stem for p in (rconfig.conf_dir() / group).glob("*.yaml"))


def _sweep_values(ov) -> List[str]:
    from hydra.core.override_parser.types import ValueType  # local: Hydra, as above

    if ov.value_type == ValueType.GLOB_CHOICE_SWEEP:
        group = ov.key_or_group
        if group not in _group_names():
            raise ConfigError(f"{ov.input_line}: glob() sweeps only work on config groups")
        return list(ov.value().filter(_group_options(group)))
    if not ov.is_discrete_sweep():
        raise ConfigError(f"{ov.input_line}: only discrete sweeps (a,b,c / range / glob) can be expanded")
    return list(ov.sweep_string_iterator())


# --------------------------------------------------------------------------- composition
class _Composer:
    """Composes many points fast: one Hydra composition per set of group choices."""

    def __init__(self) -> None:
        self._groups = set(_group_names())
        self._bases: Dict[Tuple[str, ...], Any] = {}
        self._parsed: Dict[str, Any] = {}
        self._plain: Dict[Tuple[str, ...], Any] = {}
        self._typed: Dict[Tuple[Tuple[str, ...], str], Any] = {}

    def _parse(self, overrides: List[str]) -> list:
        """Parsed overrides, each string parsed once (a 10,000-point sweep repeats them)."""
        missing = [s for s in overrides if s not in self._parsed]
        if missing:
            for s, ov in zip(missing, parse_overrides(missing)):
                self._parsed[s] = ov
        return [self._parsed[s] for s in overrides]

    def compose(self, overrides: List[str]) -> Dict[str, Any]:
        parsed = self._parse(overrides)
        for ov in parsed:     # the fast path resolves a value without the checks of compose
            rconfig.check_override_value(ov.key_or_group, ov.value())
        group_ovs, value_ovs = [], []
        fast = True
        for s, ov in zip(overrides, parsed):
            if ov.type.name != "CHANGE" or ov.package is not None or "/" in ov.key_or_group:
                fast = False
            elif ov.key_or_group in self._groups:
                group_ovs.append(s)
            else:
                value_ovs.append(ov)
        if fast:
            try:
                return self._fast(tuple(group_ovs), value_ovs)
            except (ConfigError, OmegaConfBaseException, ValueError, TypeError, KeyError, AttributeError,
                    IndexError) as exc:
                # a bad point: the canonical composition below gives the message (or the config)
                _log.debug("fast composition of %s failed (%s: %s); composing with Hydra",
                           overrides, type(exc).__name__, exc)
        return rconfig.to_plain(rconfig.compose(overrides))

    def _fast(self, group_ovs: Tuple[str, ...], value_ovs: list) -> Dict[str, Any]:
        if group_ovs not in self._bases:
            try:
                self._bases[group_ovs] = rconfig.compose(list(group_ovs))
            except ConfigError as exc:
                self._bases[group_ovs] = exc
        base = self._bases[group_ovs]
        if isinstance(base, Exception):
            raise base
        plain = self._fast_plain(group_ovs, base, value_ovs)
        if plain is not None:
            rconfig.validate(plain)
            return plain
        cfg = copy.deepcopy(base)
        for ov in value_ovs:     # as hydra's ConfigLoaderImpl._apply_overrides_to_config
            OmegaConf.update(cfg, ov.key_or_group, ov.value(), merge=True)
        plain = rconfig.to_plain(cfg)
        rconfig.validate(plain)
        return plain


    def _fast_plain(self, group_ovs: Tuple[str, ...], base: Any, value_ovs: list) -> Optional[Dict[str, Any]]:
        """The point as a plain copy of the composed base with each override's value set,
        when every override sets an existing scalar leaf of a base without interpolations:
        the value each override string gives (typed and checked by OmegaConf against the
        schema, once per distinct string) is what ``OmegaConf.update`` on a copy would set.
        None when that does not hold (the caller composes the slow way)."""
        if group_ovs not in self._plain:
            scratch = copy.deepcopy(base)
            plain = rconfig.to_plain(base)
            self._plain[group_ovs] = (plain, scratch, not _has_interpolation(base))
        plain, scratch, exact = self._plain[group_ovs]
        if not exact:
            return None
        values = []
        for ov in value_ovs:
            key = (group_ovs, ov.input_line or f"{ov.key_or_group}={ov.value()}")
            if key not in self._typed:
                self._typed[key] = _typed_value(scratch, ov)
            v = self._typed[key]
            if v is _SLOW:
                return None
            values.append((ov.key_or_group, v))
        out = _copy_plain(plain)
        for path, v in values:
            node = out
            *head, last = path.split(".")
            for part in head:
                node = node[part]
            node[last] = v
        return out


_SLOW = object()


def _has_interpolation(cfg: Any) -> bool:
    if isinstance(cfg, DictConfig):
        keys: list = list(cfg.keys())
    elif isinstance(cfg, ListConfig):
        keys = list(range(len(cfg)))
    else:
        return False
    for k in keys:
        if OmegaConf.is_interpolation(cfg, k):
            return True
        node = cfg._get_node(k)
        if isinstance(node, (DictConfig, ListConfig)) and _has_interpolation(node):
            return True
    return False


def _typed_value(scratch: Any, ov: Any) -> Any:
    """The plain value ``OmegaConf.update(cfg, key, value, merge=True)`` sets at an existing
    scalar leaf (raising as it does for a bad value), or _SLOW for anything else."""
    key = ov.key_or_group
    parent_path, _, last = key.rpartition(".")
    parent = OmegaConf.select(scratch, parent_path) if parent_path else scratch
    if not isinstance(parent, DictConfig) or last not in parent:
        return _SLOW
    if isinstance(parent._get_node(last), (DictConfig, ListConfig)):
        return _SLOW
    value = ov.value()
    if isinstance(value, (dict, list)) or (isinstance(value, str) and "${" in value):
        return _SLOW     # an interpolation resolves against the point's other overrides
    OmegaConf.update(scratch, key, value, merge=True)
    out = OmegaConf.select(scratch, key)
    if isinstance(out, (DictConfig, ListConfig)):
        return _SLOW
    return out


def _copy_plain(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _copy_plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_copy_plain(v) for v in obj]
    return obj


# --------------------------------------------------------------------------- axes
def _grid_axes(grid: Dict[str, Any]) -> List[Axis]:
    """The axes of a composed ``grid`` block (every key present: config.GridConfig)."""
    axes = []
    for i, entry in enumerate(grid["axes"]):
        if not isinstance(entry, dict) or not entry:
            raise ConfigError(f"grid {grid['name']!r}: axes[{i}] must map keys to lists of values")
        keys = tuple(entry)
        lists = []
        for k in keys:
            vals = entry[k]
            if not isinstance(vals, (list, tuple)) or len(vals) == 0:
                raise ConfigError(f"grid {grid['name']!r}: axis {k} needs a non-empty list of values")
            lists.append([_value_str(v) for v in vals])
        n = {len(v) for v in lists}
        if len(n) != 1:
            raise ConfigError(f"grid {grid['name']!r}: zipped keys {', '.join(keys)} need "
                              f"equally long value lists (got {[len(v) for v in lists]})")
        axes.append(Axis(keys, tuple(zip(*lists)), "grid"))
    return axes


def _without_key(axes: List[Axis], key: str) -> Tuple[List[Axis], Optional[int]]:
    """Remove ``key`` from the axes; returns the new axes and where a whole axis was removed."""
    out, where = [], None
    for ax in axes:
        if key not in ax.keys:
            out.append(ax)
            continue
        if ax.keys == (key,):
            where = len(out)
            continue
        j = ax.keys.index(key)
        keys = ax.keys[:j] + ax.keys[j + 1:]
        steps = tuple(s[:j] + s[j + 1:] for s in ax.steps)
        out.append(Axis(keys, steps, ax.source))
    return out, where


def _key(o: str) -> str:
    return o.split("=", 1)[0].lstrip("+~")



def _get_path(cfg: Dict[str, Any], path: str) -> Any:
    if path == "duration_s":
        return rconfig.duration_s(cfg)
    node: Any = cfg
    for part in path.split("."):
        if not isinstance(node, dict) or part not in node:
            return None
        node = node[part]
    return node


def coord_name(key: str) -> str:
    """Coordinate name of a config key (standard names first, else dots -> underscores)."""
    if key in STANDARD_COORDS:
        return key
    if key in _PATH_TO_COORD:
        return _PATH_TO_COORD[key]
    return key.replace(".", "_").replace("/", "_")


def coord_path(key: str, groups: Iterable[str]) -> str:
    """Dotted config path a coordinate of axis key ``key`` reads (group -> its ``name``)."""
    if key in STANDARD_COORDS:
        return STANDARD_COORDS[key]
    if key in set(groups):
        return f"{key}.name"
    return key


def coord_value(cfg: Dict[str, Any], path: str) -> Any:
    v = _get_path(cfg, path)
    if isinstance(v, (list, dict)) or v is None:
        return json.dumps(v)
    return v


def point_coords(cfg: Dict[str, Any], coord_names: Dict[str, str]) -> Dict[str, Any]:
    return {name: coord_value(cfg, path) for name, path in coord_names.items()}


def varying_paths(configs: Sequence[Dict[str, Any]]) -> List[str]:
    """Scalar physics leaves whose value differs across ``configs``."""
    if len(configs) < 2:
        return []
    flats = [flatten(rconfig.physics_dict(c)) for c in configs]
    keys = list(flats[0])
    out = []
    for k in keys:
        vals = [f.get(k) for f in flats]
        if any(isinstance(v, (list, dict)) for v in vals):
            continue
        if any(v != vals[0] for v in vals[1:]):
            out.append(k)
    return out


# --------------------------------------------------------------------------- expansion
def expand(overrides: Sequence[str] = ()) -> Plan:
    """Expand command-line overrides (and the grid they select) into a validated Plan.

    Raises :class:`ConfigError` naming the point and the key when any point is invalid;
    nothing is started before every point has composed.
    """
    overrides = list(overrides)
    parsed = parse_overrides(overrides)
    execution: List[str] = []
    fixed_user: List[Tuple[str, str]] = []          # (key, override)
    sweeps: List[Tuple[str, List[str]]] = []         # (key, values)
    for s, ov in zip(overrides, parsed):
        key = ov.key_or_group
        if _is_execution(key):
            if ov.is_sweep_override():
                raise ConfigError(f"{s}: {key.split('.')[0]} is an execution setting and cannot be swept "
                                  "(run one sweep per grid / cluster / store)")
            execution.append(s)
        elif ov.is_sweep_override():
            vals = _sweep_values(ov)
            if not vals:
                raise ConfigError(f"{s}: the sweep has no values")
            sweeps.append((ov.get_key_element(), vals))
        else:
            fixed_user.append((ov.get_key_element(), s))

    base = rconfig.to_plain(rconfig.compose(execution))
    grid = base["grid"]
    axes = _grid_axes(grid)
    fixed = list(grid["overrides"])
    user_keys = {k.lstrip("+~") for k, _ in fixed_user} | {k.lstrip("+~") for k, _ in sweeps}
    fixed = [o for o in fixed if _key(o) not in user_keys]
    for key, s in fixed_user:
        axes, _ = _without_key(axes, key.lstrip("+~"))
        fixed.append(s)
    for key, vals in sweeps:
        axes, where = _without_key(axes, key.lstrip("+~"))
        ax = Axis((key,), tuple((v,) for v in vals), "command line")
        if where is None:
            axes.append(ax)
        else:
            axes.insert(where, ax)

    composer = _Composer()
    groups = composer._groups
    points: List[Point] = []
    seen: Dict[str, int] = {}
    errors: Dict[str, List[str]] = {}      # message -> labels of the points it concerns
    worst: Dict[str, Tuple[float, str]] = {}     # memory refusals: key -> (largest need, its message)
    n_bad = 0
    n_total = 1
    for ax in axes:
        n_total *= len(ax)
    for k, steps in enumerate(itertools.product(*[range(len(ax)) for ax in axes]), start=1):
        axis_ovs = [o for ax, i in zip(axes, steps) for o in ax.overrides(i)]
        ovs = execution + fixed + axis_ovs
        label = " ".join(axis_ovs) or "(single point)"
        try:
            cfg = composer.compose(ovs)
        except ConfigError as exc:
            group = str(exc)
            if isinstance(exc, rconfig.MemoryEstimateError):
                # one line per setting, whatever each point's estimate: the largest is said
                group = f"memory {exc.key}"
                if group not in worst or exc.need > worst[group][0]:
                    worst[group] = (exc.need, str(exc))
            errors.setdefault(group, []).append(f"point {k}/{n_total} ({label})")
            n_bad += 1
            if n_bad >= 10:
                break
            continue
        rid = rconfig.run_id(cfg)
        if rid in seen:
            continue
        seen[rid] = len(points)
        points.append(Point(ovs, cfg, rid, rconfig.instrument_id(cfg), label=label))
    if errors:
        lines = []
        for msg, where in errors.items():
            msg = worst[msg][1] if msg in worst else msg
            more = f" and {len(where) - 1} more" if len(where) > 1 else ""
            lines.append(f"{msg}  [at {where[0]}{more}]")
        stop = " (stopped after 10 bad points)" if n_bad >= 10 else ""
        sep = " " if len(lines) == 1 else "\n  "       # one line per distinct error
        raise ConfigError(f"invalid sweep{stop}:{sep}" + "\n  ".join(lines))

    coord_names = dict(STANDARD_COORDS)
    cube_dims: List[str] = []
    for ax in axes:
        for j, k in enumerate(ax.keys):
            name = coord_name(k.lstrip("+~"))
            coord_names.setdefault(name, coord_path(k.lstrip("+~"), groups))
            if j == 0 and name not in cube_dims:
                cube_dims.append(name)
    for path in varying_paths([p.config for p in points]):
        coord_names.setdefault(coord_name(path), path)
    for p in points:
        p.coords = point_coords(p.config, coord_names)
    return Plan(grid_name=str(grid["name"]), axes=axes, fixed=fixed,
                execution=execution, points=points, duplicates=n_total - len(points),
                base={k: base[k] for k in rconfig.EXECUTION_KEYS}, coord_names=coord_names,
                cube_dims=cube_dims, cluster_config=rconfig.cluster_config(base["cluster"]))
