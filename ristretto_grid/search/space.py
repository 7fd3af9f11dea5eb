"""Search spaces: ``conf/search/<name>.yaml`` -> a validated :class:`SearchSpec`.

A search space is a YAML file of the search settings and one range per design key, each
written in Hydra's override grammar (the grammar of sweep overrides)::

    params:
      xao.gain: interval(0.2, 1.0)             # float (int keys: integers in the interval)
      xao.rate_hz: choice(1000, 2000, 4000)    # any listed value
      xao.delay_frames: range(1, 3)            # 1, 2 (stop excluded, as Python's range)
      xao.detector_gain: tag(log, interval(1, 100))   # log-uniform

Adding an axis is one line under ``params``. On the command line, ``KEY=interval(...)`` (or
``choice`` / ``range``) adds or replaces a range, ``KEY=VALUE`` pins a key for every trial
(and removes its range), ``search.SETTING=VALUE`` changes a setting (``search.stage1.trials=50``); ``search=FILE.yaml``
reads a search space from a file outside ``conf/search/``.

Every key is checked before anything runs: an unknown key, an empty range and a value of the
wrong type (or one the run schema refuses) raise :class:`ConfigError` naming the key.
"""
from __future__ import annotations

import copy
import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Sequence, Tuple

import optuna
import yaml
from hydra.core.override_parser.types import ValueType
from omegaconf import OmegaConf

from .. import config as rconfig
from ..config import ConfigError
from ..grid.expand import _Composer, _is_execution, _value_str, parse_overrides

#: Objectives a search may minimise (name -> what it is).
OBJECTIVES = {
    "rho_star": "log10 of rho_star_mean (stellar leakage of the outer fibers), weighted over the conditions",
    "integration_time": "log10 of relative_integration_time, weighted over the conditions",
    "rate_hz": "the loop rate xao.rate_hz [Hz] (the cost in frame rate)",
}
SAMPLERS = ("auto", "tpe", "tpe_independent", "cmaes", "nsga2", "random")

#: The settings of a search and their defaults (every key of a search file but ``params``).
DEFAULTS: Dict[str, Any] = {
    "name": "",
    "description": "",
    "overrides": [],                     # Hydra overrides applied to every trial
    "conditions": {"p50": 1.0},          # condition -> weight (how often it occurs)
    "objectives": ["rho_star"],
    "sampler": "auto",
    "seed": 0,                           # the sampler's seed
    # stage 1 screens at the fidelity stage 2 runs end to end (so its rank agreement compares like with like)
    # parallel: trials in flight at once (0: one per worker slot of the cluster; 1: sequential,
    # so that a seeded sampler proposes the same trials whatever the timing)
    "stage1": {"trials": 200, "runner": "ristretto_grid.fourier.model:simulate_fourier", "seed": 1,
               "fidelity": "quick", "parallel": 0},
    # conditions: the conditions a stage runs (a subset of the search's; null: all of them)
    # diverse: the top k take at most one design per combination of the choice() params (the
    # best of each), so that k near-copies of one design (a continuous optimum) are not run k times
    "stage2": {"top_k": 5, "seeds": [1, 2, 3], "fidelity": "quick", "conditions": None, "diverse": True},
    "stage3": {"top": 1, "seeds": [1, 2, 3], "fidelity": "paper", "conditions": None},
}


@dataclass(frozen=True)
class Param:
    """One design axis: a config key and its Optuna distribution."""
    key: str
    kind: str                    # float | int | choice
    low: float = math.nan
    high: float = math.nan
    step: float = 0.0            # int: step (>= 1)
    log: bool = False
    choices: Tuple[Any, ...] = ()
    text: str = ""               # as written
    encoded: bool = False        # choices held as override text (lists: Optuna stores only scalars)

    def distribution(self) -> Any:

        if self.kind == "float":
            return optuna.distributions.FloatDistribution(self.low, self.high, log=self.log)
        if self.kind == "int":
            return optuna.distributions.IntDistribution(int(self.low), int(self.high), log=self.log,
                                                        step=int(self.step or 1))
        return optuna.distributions.CategoricalDistribution(list(self.choices))

    def override(self, value: Any) -> str:

        return f"{self.key}={value if self.encoded else _value_str(value)}"


@dataclass
class SearchSpec:
    """A validated search: its design axes and settings (see :data:`DEFAULTS`)."""
    name: str
    params: List[Param]
    settings: Dict[str, Any]
    fixed: List[str] = field(default_factory=list)       # physics overrides of every trial
    execution: List[str] = field(default_factory=list)   # store= / cluster.* overrides

    @property
    def conditions(self) -> Dict[str, float]:
        return dict(self.settings["conditions"])

    def stage_conditions(self, stage: int) -> Dict[str, float]:
        """The conditions (and weights) stage ``stage`` runs."""
        sel = None if stage == 1 else self.settings[f"stage{stage}"]["conditions"]
        return {c: w for c, w in self.conditions.items() if sel is None or c in sel}

    @property
    def objectives(self) -> List[str]:
        return list(self.settings["objectives"])

    def distributions(self) -> Dict[str, Any]:
        return {p.key: p.distribution() for p in self.params}

    def definition(self) -> Dict[str, Any]:
        """What identifies the search (kept in the study; a resume with another one is refused)."""
        return {"name": self.name, "params": {p.key: p.text for p in self.params},
                "fixed": list(self.fixed), "conditions": self.conditions, "objectives": self.objectives,
                "stage1_runner": self.settings["stage1"]["runner"]}


def search_dir() -> Path:
    return rconfig.conf_dir() / "search"


def available() -> List[str]:
    return sorted(p.stem for p in search_dir().glob("*.yaml"))


def _parse_one(key: str, text: str) -> Any:

    try:
        return parse_overrides([f"{key}={text}"])[0]
    except ConfigError as exc:
        raise ConfigError(f"search param {key}: cannot parse {text!r} ({str(exc).splitlines()[0]})") from None


def _is_range(ov: Any) -> bool:
    return ov.is_sweep_override()


def _schema_type(key: str) -> Any:
    """The Python type a schema leaf holds, from the dataclass annotations (Optional[float] ->
    float; dict: a section; None: a config group or no such leaf)."""

    cls: Any = rconfig.RunConfig
    parts = key.split(".")
    for i, part in enumerate(parts):
        if not dataclasses.is_dataclass(cls):
            return None
        hints = typing.get_type_hints(cls)
        if part not in hints:
            return None
        t = hints[part]
        if typing.get_origin(t) is typing.Union:
            args = [a for a in typing.get_args(t) if a is not type(None)]
            t = args[0] if len(args) == 1 else object
        if dataclasses.is_dataclass(t):
            if i == len(parts) - 1:
                return dict
            cls = t
            continue
        if i < len(parts) - 1:
            return None
        origin = typing.get_origin(t)
        if origin in (list, tuple, typing.List, typing.Tuple):
            return list
        if origin in (dict, typing.Dict):
            return dict
        return t if isinstance(t, type) else object
    return None


def _group_options(group: str) -> List[str]:
    return sorted(p.stem for p in (rconfig.conf_dir() / group).glob("*.yaml"))


def make_param(key: str, ov: Any) -> Param:
    """The :class:`Param` of a parsed range override (ConfigError naming ``key`` when bad)."""

    text = ov.input_line.split("=", 1)[1] if ov.input_line else str(ov.value())
    groups = {p.name for p in rconfig.conf_dir().iterdir() if p.is_dir()} - {"search"}
    is_group = key in groups
    if not is_group and key not in rconfig.schema_keys():
        hint = rconfig._did_you_mean(key, rconfig.schema_keys() + sorted(groups))
        raise ConfigError(f"search param {key}: unknown config key{hint}")
    t = None if is_group else _schema_type(key)
    if not is_group and t is dict:
        raise ConfigError(f"search param {key}: is a section, not a value")
    v = ov.value()
    tags = set(getattr(v, "tags", set()) or ())
    log = "log" in tags
    if ov.value_type == ValueType.INTERVAL_SWEEP:
        if is_group or t not in (int, float):
            raise ConfigError(f"search param {key}: interval() needs a numeric key "
                              f"({key} is {'a config group' if is_group else t.__name__}); use choice()")
        lo, hi = float(v.start), float(v.end)
        if t is int:
            lo, hi = math.ceil(lo), math.floor(hi)
        if not lo < hi:
            raise ConfigError(f"search param {key}: the range {text} is empty (needs low < high)")
        if log and lo <= 0:
            raise ConfigError(f"search param {key}: a log range needs low > 0 (got {text})")
        return Param(key, "int" if t is int else "float", lo, hi, 1 if t is int else 0.0, log, text=text)
    if ov.value_type == ValueType.RANGE_SWEEP:
        vals = list(ov.sweep_iterator())
        if not vals:
            raise ConfigError(f"search param {key}: the range {text} is empty")
        if t is int and all(float(x).is_integer() for x in vals) and len(vals) > 1:
            return Param(key, "int", int(vals[0]), int(vals[-1]), int(v.step), log, text=text)
        return _choice(key, vals, t, is_group, text)
    if ov.value_type in (ValueType.CHOICE_SWEEP, ValueType.SIMPLE_CHOICE_SWEEP):
        return _choice(key, list(v.list), t, is_group, text)
    raise ConfigError(f"search param {key}: use interval(), choice() or range() (got {text})")


def _choice(key: str, vals: List[Any], t: Any, is_group: bool, text: str) -> Param:
    if not vals:
        raise ConfigError(f"search param {key}: choice() is empty")
    if is_group:
        opts = _group_options(key)
        bad = [x for x in vals if str(x) not in opts]
        if bad:
            raise ConfigError(f"search param {key}: no option {bad[0]!r} in conf/{key}/ (options: {', '.join(opts)})")
        return Param(key, "choice", choices=tuple(str(x) for x in vals), text=text)
    out = []
    for x in vals:
        ok = (isinstance(x, t) and not (t is int and isinstance(x, bool))) or (t is float and isinstance(x, int)
                                                                              and not isinstance(x, bool))
        if not ok:
            raise ConfigError(f"search param {key}: {x!r} is not a {t.__name__} (wrong type for this key)")
        out.append(float(x) if t is float else x)
    if len(set(map(repr, out))) != len(out):
        raise ConfigError(f"search param {key}: choice() lists a value twice")
    if any(isinstance(x, (list, tuple, dict)) for x in out):
        return Param(key, "choice", choices=tuple(_value_str(x) for x in out), text=text, encoded=True)
    return Param(key, "choice", choices=tuple(out), text=text)


def _merge_settings(base: Dict[str, Any], new: Dict[str, Any], where: str) -> Dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in new.items():
        if k not in out:
            hint = rconfig._did_you_mean(k, list(out))
            raise ConfigError(f"{where}: unknown search setting {k}{hint}")
        if isinstance(out[k], dict) and k != "conditions":
            if not isinstance(v, dict):
                raise ConfigError(f"{where}: search setting {k} must be a mapping")
            out[k] = _merge_settings(out[k], v, f"{where}: {k}")
        else:
            out[k] = v
    return out


def _set_dotted(settings: Dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = settings
    for i, part in enumerate(parts[:-1]):
        if part not in node or not isinstance(node[part], dict):
            raise ConfigError(f"search.{dotted}: unknown search setting {'.'.join(parts[:i + 1])}")
        node = node[part]
    last = parts[-1]
    if last not in node and parts[0] != "conditions":
        hint = rconfig._did_you_mean(last, list(node))
        raise ConfigError(f"search.{dotted}: unknown search setting{hint}")
    node[last] = value


def _check_settings(s: Dict[str, Any], name: str) -> None:
    def bad(key: str, why: str) -> None:
        raise ConfigError(f"search {name}: {key}: {why}")

    conds = s["conditions"]
    if not isinstance(conds, dict) or not conds:
        bad("conditions", "needs a mapping condition -> weight, e.g. {p10: 0.25, p50: 0.5, p90: 0.25}")
    opts = _group_options("condition")
    for c, w in conds.items():
        if str(c) not in opts:
            bad(f"conditions.{c}", f"no condition {c!r} in conf/condition/ (options: {', '.join(opts)})")
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not w > 0:
            bad(f"conditions.{c}", f"the weight must be a number > 0 (got {w!r})")
    objs = s["objectives"]
    if isinstance(objs, str):
        s["objectives"] = objs = [objs]
    if not objs or any(o not in OBJECTIVES for o in objs) or len(set(objs)) != len(objs):
        bad("objectives", f"a list of distinct objectives among {', '.join(OBJECTIVES)} (got {objs!r})")
    if s["sampler"] not in SAMPLERS:
        bad("sampler", f"one of {', '.join(SAMPLERS)} (got {s['sampler']!r})")
    for key, kind, lo in (("stage1.trials", int, 1), ("stage2.top_k", int, 0), ("stage3.top", int, 0),
                          ("seed", int, 0), ("stage1.seed", int, 0), ("stage1.parallel", int, 0)):
        node: Any = s
        for part in key.split("."):
            node = node[part]
        if isinstance(node, bool) or not isinstance(node, kind) or node < lo:
            bad(key, f"an integer >= {lo} (got {node!r})")
    for st in ("stage2", "stage3"):
        seeds = s[st]["seeds"]
        if (not isinstance(seeds, (list, tuple)) or not seeds or
                any(isinstance(x, bool) or not isinstance(x, int) for x in seeds) or len(set(seeds)) != len(seeds)):
            bad(f"{st}.seeds", f"a list of distinct integer seeds (got {seeds!r})")
        if len(seeds) < 3:
            bad(f"{st}.seeds", f"at least 3 seeds (a seed mean needs a standard error; got {len(seeds)})")
    for st in ("stage1", "stage2", "stage3"):
        if st != "stage1" and s[st]["conditions"] is not None:
            sc = s[st]["conditions"]
            if (not isinstance(sc, (list, tuple)) or not sc or any(c not in conds for c in sc)):
                bad(f"{st}.conditions", f"a list of the search's conditions ({', '.join(conds)}) or null (got {sc!r})")
        fid = s[st]["fidelity"]
        if str(fid) not in _group_options("fidelity"):
            bad(f"{st}.fidelity", f"no fidelity {fid!r} in conf/fidelity/")
    if not isinstance(s["stage2"]["diverse"], bool):
        bad("stage2.diverse", f"true or false (got {s['stage2']['diverse']!r})")
    if not isinstance(s["overrides"], (list, tuple)) or any(not isinstance(o, str) for o in s["overrides"]):
        bad("overrides", "a list of override strings (key=value)")


def load(overrides: Sequence[str]) -> SearchSpec:
    """The search of ``search=NAME [overrides]`` (see the module docstring), validated."""

    overrides = list(overrides)
    names = [o.split("=", 1)[1] for o in overrides if o.startswith("search=")]
    if len(names) != 1:
        raise ConfigError(f"give one search=NAME (search spaces: {', '.join(available()) or 'none'})")
    name = names[0]
    path = Path(name) if name.endswith((".yaml", ".yml")) else search_dir() / f"{name}.yaml"
    if path.suffix in (".yaml", ".yml") and path.parent != search_dir():
        name = path.stem
    if not path.is_file():
        raise ConfigError(f"search={name}: no {path} (search spaces: {', '.join(available()) or 'none'})")
    try:
        raw = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"search={name}: {path} is not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"search={name}: {path} must be a mapping")
    raw_params = raw.pop("params", {}) or {}
    if not isinstance(raw_params, dict):
        raise ConfigError(f"search {name}: params must map config keys to ranges")
    settings = _merge_settings(DEFAULTS, raw, f"search {name}")
    settings["name"] = settings["name"] or name
    params_text: Dict[str, str] = {str(k): str(v) for k, v in raw_params.items()}
    fixed: List[str] = list(settings["overrides"])
    execution: List[str] = []
    rest = [o for o in overrides if not o.startswith("search=")]
    for s_, ov in zip(rest, parse_overrides(rest) if rest else []):
        key = ov.key_or_group
        if key.startswith("search."):
            _set_dotted(settings, key[len("search."):], ov.value())
        elif _is_execution(key):
            execution.append(s_)
        elif _is_range(ov):
            params_text[key] = s_.split("=", 1)[1]
        else:
            params_text.pop(key, None)
            fixed = [f for f in fixed if f.split("=", 1)[0] != key] + [s_]
    _check_settings(settings, name)
    fixed_keys = {f.split("=", 1)[0].lstrip("+~") for f in fixed}
    for bad in ("condition", "seed", "fidelity"):
        if bad in params_text or bad in fixed_keys:
            raise ConfigError(f"search {name}: {bad} is set by the search itself (conditions, stage seeds, "
                              "stage fidelity), not a param or override")
    params = []
    for key, text in params_text.items():
        ov = _parse_one(key, text)
        if not _is_range(ov):
            raise ConfigError(f"search param {key}: {text!r} is not a range: use interval(), choice() or range()")
        params.append(make_param(key, ov))
    if not params:
        raise ConfigError(f"search {name}: no params to search")
    spec = SearchSpec(name=str(settings["name"]), params=params, settings=settings, fixed=fixed, execution=execution)
    check_values(spec)
    if settings["sampler"] == "cmaes":
        cat = [p.key for p in params if p.kind == "choice"]
        if cat:
            raise ConfigError(f"search param {cat[0]}: sampler cmaes needs numeric ranges (interval/range), "
                              "not choice(); use sampler=tpe")
        if len(spec.objectives) > 1:
            raise ConfigError(f"search {name}: objectives: cmaes has one objective; use nsga2 for several")
    return spec


def check_values(spec: SearchSpec) -> None:
    """Compose the fixed overrides, then each range's extremes (and every choice) alone: a value
    the run schema refuses raises ConfigError naming the key. (A refused combination of values
    is a failed trial, not an error.)"""

    comp = _Composer()
    base = spec.fixed + [f"condition={next(iter(spec.conditions))}"]
    try:
        comp.compose(base)
    except ConfigError as exc:
        raise ConfigError(f"search {spec.name}: the fixed overrides do not compose: {exc}") from None
    for p in spec.params:
        for v in extremes(p):
            try:
                comp.compose(base + [p.override(v)])
            except ConfigError as exc:
                raise ConfigError(f"search param {p.key}: value {v!r} is refused: {exc}") from None


def extremes(p: Param) -> List[Any]:
    if p.kind == "choice":
        return list(p.choices)
    if p.kind == "int":
        return [int(p.low), int(p.high)]
    return [p.low, p.high]
