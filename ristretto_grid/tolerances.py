"""Tolerances of the regression check: ``conf/compare.yaml`` and a ``--tolerances`` file merged over it.

A value passes when ``|new - base| <= max(abs, rel * |base|)`` (:class:`Tolerance`).  The
physical bounds of the file (``bounds``: couplings and Strehl in [0, 1], WFE and variances
>= 0) say which values no ok run can have, whatever the baseline (:func:`out_of_bounds`).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Tuple

import numpy as np
import xarray as xr
import yaml

from .config import ConfigError, conf_dir


def default_tolerances_path() -> Path:
    return conf_dir() / "compare.yaml"


@dataclass(frozen=True)
class Tolerance:
    """Pass when ``|new - base| <= max(abs, rel * |base|)``."""
    rel: float = 0.0
    abs: float = 0.0

    def limit(self, base: np.ndarray) -> np.ndarray:
        return np.maximum(self.abs, self.rel * np.abs(base))

    def formula(self) -> str:
        if self.rel and self.abs:
            return f"max({self.abs:g}, {self.rel:g} x |baseline|)"
        if self.rel:
            return f"{self.rel:g} x |baseline|"
        return f"{self.abs:g}"

    def text(self) -> str:
        parts = []
        if self.rel:
            parts.append(f"{100 * self.rel:g} % relative")
        if self.abs:
            parts.append(f"{self.abs:g} absolute")
        return " or ".join(parts) if parts else "exact"


Bounds = Tuple[Optional[float], Optional[float]]     # (lowest, highest) allowed; None: unbounded


@dataclass
class Tolerances:
    variables: Dict[str, Tolerance]
    never: Tuple[str, ...] = ()
    n_sigma: float = 3.0
    min_seeds: int = 2
    source: str = ""
    bounds: Dict[str, Bounds] = field(default_factory=dict)
    paired: bool = True           # seed-ensemble members also judged seed by seed (same seed in the baseline)

    @classmethod
    def load(cls, path: Optional[Any] = None) -> "Tolerances":
        """The defaults (``conf/compare.yaml``) with ``path`` merged over them."""
        base = _read_yaml(default_tolerances_path())
        sources = [str(default_tolerances_path())]
        if path is not None:
            extra = _read_yaml(Path(path))
            base = _merge(base, extra)
            sources.append(str(path))
        return cls.from_dict(base, source=" + ".join(sources))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], source: str = "") -> "Tolerances":
        unknown = set(d) - {"variables", "never", "ensemble", "bounds"}
        if unknown:
            raise ConfigError(f"tolerances: unknown keys {sorted(unknown)} "
                              "(expected variables, never, ensemble, bounds)")
        never = tuple(d.get("never") or ())
        vars_: Dict[str, Tolerance] = {}
        for name, spec in (d.get("variables") or {}).items():
            if spec is None:          # `name: null` in an override file drops the variable
                continue
            if name in never:
                raise ConfigError(f"tolerances: {name} is never compared (timing or bookkeeping)")
            if isinstance(spec, (int, float)):
                spec = {"rel": spec}
            bad = set(spec) - {"rel", "abs"}
            if bad:
                raise ConfigError(f"tolerances: variable {name}: unknown keys {sorted(bad)} (rel, abs)")
            rel, ab = float(spec.get("rel", 0.0)), float(spec.get("abs", 0.0))
            if rel < 0 or ab < 0 or not (math.isfinite(rel) and math.isfinite(ab)):
                raise ConfigError(f"tolerances: variable {name}: rel and abs must be finite and >= 0")
            vars_[name] = Tolerance(rel=rel, abs=ab)
        ens = d.get("ensemble") or {}
        bad = set(ens) - {"n_sigma", "min_seeds", "paired"}
        if bad:
            raise ConfigError(f"tolerances: ensemble: unknown keys {sorted(bad)} (n_sigma, min_seeds, paired)")
        n_sigma, min_seeds = float(ens.get("n_sigma", 3.0)), int(ens.get("min_seeds", 2))
        if n_sigma <= 0 or min_seeds < 2:
            raise ConfigError("tolerances: ensemble.n_sigma must be > 0 and ensemble.min_seeds >= 2")
        paired = ens.get("paired", True)
        if not isinstance(paired, bool):
            raise ConfigError("tolerances: ensemble.paired must be true or false")
        return cls(vars_, never, n_sigma, min_seeds, source, _bounds(d.get("bounds") or {}), paired)


def _bounds(spec: Mapping[str, Any]) -> Dict[str, Bounds]:
    """``{name: [lo, hi]}`` (``null`` = unbounded on that side) -> ``{name: (lo, hi)}``."""
    if not isinstance(spec, Mapping):
        raise ConfigError("tolerances: bounds must be a mapping of variable: [lowest, highest]")
    out: Dict[str, Bounds] = {}
    for name, b in spec.items():
        if b is None:             # `name: null` in an override file drops the bound
            continue
        try:
            lo, hi = (None if x is None else float(x) for x in b)
        except (TypeError, ValueError):
            raise ConfigError(f"tolerances: bounds of {name} must be [lowest, highest] (null: unbounded), "
                              f"not {b!r}") from None
        if lo is not None and hi is not None and lo > hi:
            raise ConfigError(f"tolerances: bounds of {name}: {lo:g} > {hi:g}")
        out[str(name)] = (lo, hi)
    return out


def out_of_bounds(values: Any, bounds: Bounds) -> np.ndarray:
    """Mask of the elements of ``values`` that are infinite or outside ``bounds`` (NaN is not:
    whether a NaN is a fault depends on the other runs, see analysis.compare)."""
    v = np.asarray(values, dtype=float)
    lo, hi = bounds
    with np.errstate(invalid="ignore"):
        bad = np.isinf(v)
        if lo is not None:
            bad |= v < lo
        if hi is not None:
            bad |= v > hi
    return bad


def bounds_text(bounds: Bounds) -> str:
    lo, hi = bounds
    if lo is not None and hi is not None:
        return f"[{lo:g}, {hi:g}]"
    return f">= {lo:g}" if lo is not None else (f"<= {hi:g}" if hi is not None else "any")


def _read_yaml(path: Path) -> Dict[str, Any]:
    try:
        d = yaml.safe_load(Path(path).read_text()) or {}
    except FileNotFoundError as exc:
        raise ConfigError(f"no tolerance file {path}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"tolerance file {path}: {exc}") from exc
    if not isinstance(d, dict):
        raise ConfigError(f"tolerance file {path} must be a mapping")
    return d


def _merge(a: Mapping[str, Any], b: Mapping[str, Any]) -> Dict[str, Any]:
    out = copy.deepcopy(dict(a))
    for k, v in b.items():
        if k in ("variables", "ensemble", "bounds") and isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            merged = dict(out[k])
            merged.update(v)
            out[k] = merged
        else:
            out[k] = v
    return out


def invalid_values(ds: xr.Dataset, ok: np.ndarray, tol: Tolerances, names: Any = (),
                   reference: Optional[Dict[str, np.ndarray]] = None,
                   values: Optional[Callable[[str], np.ndarray]] = None,
                   groups: Optional[List[Any]] = None) -> List[Tuple[int, str, int, float, str, int, int]]:
    """Impossible values of the ok runs (mask ``ok``) of ``ds``: ``(run index, variable, first bad
    flat element, its value, why, bad elements, elements)`` per run and variable.

    A variable is checked when it has bounds or is in ``names``.  Bad: infinite, outside the
    bounds, or NaN where the same config computed a number: another ok run of the same group
    (``groups[i]``: the grid point without its seed) or ``reference[name][i]`` (the matched run
    of the other store).  A NaN that every run of the config has (the central fiber's planet
    coupling, couplings of a run without the IFU) is not a fault.  ``values(name)`` reads a
    variable (default: from ``ds``)."""
    values = values or (lambda name: np.asarray(ds[name].values, dtype=float))
    out: List[Tuple[int, str, int, float, str, int, int]] = []
    ok = np.asarray(ok, bool)
    if not ok.any():
        return out
    members: Dict[Any, List[int]] = {}
    for i in np.flatnonzero(ok):
        members.setdefault(groups[i] if groups is not None else i, []).append(int(i))
    for name in list(tol.bounds) + [n for n in names if n not in tol.bounds]:
        if name not in ds.data_vars or ds[name].dims[:1] != ("run",) or ds[name].dtype.kind not in "fiu":
            continue
        v = np.asarray(values(name), dtype=float).reshape(ds.sizes["run"], -1)
        bad = out_of_bounds(v, tol.bounds.get(name, (None, None)))
        nan = np.isnan(v)
        elsewhere = np.zeros_like(nan)
        for idx in members.values():
            if len(idx) > 1:
                fin = ~nan[idx]
                elsewhere[idx] = (fin.sum(axis=0)[None, :] - fin) > 0      # finite in another run of the group
        if reference is not None and name in reference:
            elsewhere |= np.isfinite(reference[name].reshape(v.shape))
        bad |= nan & elsewhere
        bad &= ok[:, None]
        for i in np.flatnonzero(bad.any(axis=1)):
            k = int(np.argmax(bad[i]))
            x = float(v[i, k])
            why = ("NaN" if math.isnan(x) else "inf" if math.isinf(x)
                   else f"outside {bounds_text(tol.bounds[name])}")
            out.append((int(i), name, k, x, why, int(bad[i].sum()), int(v.shape[1])))
    return out
