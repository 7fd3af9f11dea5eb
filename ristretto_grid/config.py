"""Configuration schema of a run: dataclasses registered with Hydra's ConfigStore.

The YAML tree in ``conf/`` fills these schemas; because every group is backed by a
dataclass, a misspelled key or a value of the wrong type fails at composition with
a message naming the key.  Physical values are SI unless the name says otherwise
(``seeing_arcsec``, ``rate_hz``, ``wind_mps``).

Public API
----------
``compose(overrides)``     -> validated :class:`omegaconf.DictConfig` (structured)
``to_plain(cfg)``          -> plain ``dict`` (what workers receive)
``validate(cfg)``          -> raises :class:`ConfigError` on unphysical values
``run_id(cfg)``            -> hash of the physics of a run (seed included)
``instrument_id(cfg)``     -> hash of the parts that define the calibration
"""
from __future__ import annotations

import copy
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

ARCSEC_RAD = 4.84813681109536e-06

#: Science wavelengths of SPEC section 1 [m].
SCIENCE_WAVELENGTHS_M = [620e-9, 675e-9, 730e-9, 785e-9, 840e-9]


class ConfigError(ValueError):
    """A configuration value is out of its physical or allowed range."""


# --------------------------------------------------------------------------- schema
@dataclass
class ConditionConfig:
    name: str = "p50"
    seeing_arcsec: float = 0.76   # zenith seeing at 500 nm
    wind_mps: float = 9.5         # 5/3-moment effective wind of the profile


@dataclass
class AtmosphereConfig:
    name: str = "paranal10"
    enabled: bool = True
    outer_scale_m: float = 20.0
    heights_m: List[float] = field(default_factory=lambda: [30.0, 140.0, 281.0, 562.0, 1125.0, 2250.0, 4500.0, 7750.0, 11000.0, 14000.0])
    fractions: List[float] = field(default_factory=lambda: [0.59, 0.02, 0.04, 0.06, 0.01, 0.05, 0.09, 0.04, 0.05, 0.05])
    # Optional: when null the 10-layer Paranal winds are interpolated at each height.
    speeds_mps: Optional[List[float]] = field(default_factory=lambda: [6.6, 5.9, 5.1, 4.5, 5.1, 8.3, 16.3, 10.2, 14.3, 17.5])
    directions_deg: Optional[List[float]] = field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0, 90.0, -90.0, -90.0, 90.0, 0.0, 0.0])
    # site conditions for the refractive index (Ciddor 1996)
    pressure_hpa: float = 744.0
    temperature_c: float = 10.0
    relative_humidity: float = 0.15
    co2_ppm: float = 450.0
    parallactic_angle_deg: float = 0.0   # direction of the DAR pupil shift in the pupil plane
    chromatic_shift: bool = True          # per-wavelength layer footprints (DAR)
    density_weighted_height: bool = True  # H_eff(h) = int_0^h rho/rho0, else h
    subpixel: str = "oversampled"         # sub-pixel translation: oversampled (x4 screens + bilinear) | bilinear


@dataclass
class FidelityConfig:
    name: str = "quick"
    pupil_px: int = 96            # pixels across the 8 m pupil
    n_subap: int = 48             # WFS subapertures across
    hodm_actuators: int = 41      # HODM actuators across
    lodm_actuators: int = 11      # LODM actuators across (ALPAO 97)
    n_modes: int = 1000           # controlled KL modes
    duration_s: float = 0.5       # default simulated time of a run
    pyramid_padding: int = 3      # focal-plane field of the pyramid = padding x pupil
    # storage of the reconstructors in the frame loop's matvec: int16 (row-scaled fixed point,
    # half the memory traffic, relative error ~1e-5; control/reconstructor.py) | float32
    reconstructor_dtype: str = "int16"


@dataclass
class DetectorConfig:
    flux_photons_per_ms: float = 4.1e5
    excess_noise_factor: float = 1.3
    duty_cycle: float = 0.8
    read_noise_e: float = 0.3
    # excess noise (variance x F): scaled_poisson = F x Poisson(N / F) (0.3 ms cheaper per frame
    # at paper sampling), gamma = gamma-distributed gain per photo-electron
    excess_model: str = "scaled_poisson"


@dataclass
class RWFSConfig:
    type: str = "pyramid"          # pyramid | zernike
    sides: int = 3
    modulation_lod: float = 0.0    # modulation radius in lambda/D (0: unmodulated)
    modulation_steps: int = 12
    wavelength_m: float = 1600e-9
    band_m: List[float] = field(default_factory=lambda: [1500e-9, 1700e-9])
    polychromatic: bool = False
    n_wavelengths: int = 3         # when polychromatic
    valid_threshold: float = 0.5   # min. illumination of a subaperture for its signals to be used
    detector: DetectorConfig = field(default_factory=DetectorConfig)


@dataclass
class BWFSConfig:
    enabled: bool = True
    type: str = "zernike"
    phase_shift_rad: float = 0.39269908169872414   # pi/8
    dot_diameter_lod: float = 1.06
    wavelength_m: float = 925e-9
    band_m: List[float] = field(default_factory=lambda: [850e-9, 1000e-9])
    first_mode: int = 1            # KL modes handed to the B-WFS after t_switch (1-based, inclusive)
    last_mode: int = 100
    gain: float = 0.5
    valid_threshold: float = 0.5
    # hand-over gate: the B-WFS takes its modes only once its mean optical gain on the residual
    # is >= this (a pi/8 Zernike WFS far in its non-linear regime would destabilise the loop);
    # re-checked every xao.optical_gain_update_s. 0 disables the gate.
    min_optical_gain: float = 0.3
    detector: DetectorConfig = field(default_factory=lambda: DetectorConfig(flux_photons_per_ms=1.3e5))


@dataclass
class XaoConfig:
    name: str = "goal"
    rate_hz: float = 4000.0
    delay_frames: int = 1
    gain: float = 1.0
    leak: float = 0.0                    # integrator leak per frame
    t_switch_s: float = 0.1              # R-WFS alone until then, then the B-WFS takes its modes
    bootstrap_frames: int = 40           # gains ramped from bootstrap_gain_factor to 1 over these frames
    bootstrap_gain_factor: float = 0.3
    bootstrap_mode_fraction: float = 0.1 # controlled modes grow from this fraction to all over the ramp
    # Modulated bootstrap of an unmodulated pyramid R-WFS: for the first bootstrap_s the loop runs on
    # the same pyramid modulated at bootstrap_modulation_lod (first bootstrap_modes modes), then hands
    # over to the unmodulated sensor with its optical gains measured. 0 disables it.
    bootstrap_modulation_lod: float = 5.0
    # capped at fidelity.n_modes, so the default is all controlled modes at quick (1000) and paper
    # (1200): with 300, the hand-over came at 230 nm (p90 / airmass 2) with under-estimated
    # optical gains, and each re-acquisition restarted the other modes from zero (control/loop.py)
    bootstrap_modes: int = 1200
    bootstrap_s: float = 0.03
    # Loss of lock of the unmodulated pyramid: residual above relock_rad_1600 for relock_time_s
    # -> re-acquire from a flat HODM on the modulated sensor for bootstrap_s; the max_relocks-th
    # re-acquisition is final (modulated to the end of the run); 0: no re-acquisition.
    # R-WFS hand-over gate: the loop leaves the modulated bootstrap sensor for the unmodulated one
    # only once the latter's mean optical gain on the residual is >= this (re-checked every
    # optical_gain_update_s; dimensionless, 0 = off, hand over after bootstrap_s). Measured at
    # quick (goal) after the acquisition: 0.63 at p90 / airmass 2, 0.736-0.91 at p10-p75 / X1,
    # p75 / X2, p90 / X1 and X1.25; 0.68 keeps p90 / X2 modulated (no loss of lock, ~2.5x slower).
    rwfs_min_optical_gain: float = 0.0
    relock_rad_1600: float = 0.8
    relock_time_s: float = 0.002
    max_relocks: int = 10
    optical_gain: str = "convolutional"  # none | convolutional
    optical_gain_update_s: float = 0.05  # OG re-estimated from the running long-exposure PSF
    offload_rate_hz: float = 500.0
    offload_gain: float = 0.3
    offload_modes: int = 20              # KL modes offloaded from the HODM to the LODM
    reconstructor_rcond: float = 1e-3    # truncation of the pseudo-inverse (relative singular value)
    divergence_rad_1600: float = 1.0     # residual RMS phase at 1600 nm that counts as diverging
    divergence_time_s: float = 0.01      # ... for longer than this
    rwfs: RWFSConfig = field(default_factory=RWFSConfig)
    bwfs: BWFSConfig = field(default_factory=BWFSConfig)


@dataclass
class DMConfig:
    hodm_coupling: float = 0.15          # influence of an actuator at its neighbour
    hodm_stroke_m: float = 3.5e-6        # surface stroke (commands clipped to +-stroke/2)
    hodm_min_illumination: float = 0.3   # actuators kept: >= this fraction of the IF volume on the pupil
    hodm_dynamics: bool = False
    hodm_resonance_hz: float = 4000.0
    hodm_damping: float = 0.99
    dead_actuators: List[int] = field(default_factory=list)
    lodm_enabled: bool = True
    lodm_coupling: float = 0.3
    lodm_stroke_m: float = 40e-6
    lodm_rise_time_s: float = 1e-3


@dataclass
class PiaanConfig:
    enabled: bool = True
    n_nulls: int = 3
    null_positions_lod: List[float] = field(default_factory=lambda: [1.8, 2.05, 2.35])
    gaussian_width: float = 1.0          # Gaussian width of the apodisation in units of the pupil radius
    fiber_separation_lod: float = 2.0    # at lambda0
    lambda0_m: float = 730e-9
    planet_separation_lod: Optional[float] = None   # null: planet centred on each outer fiber
    decimation: int = 1                  # couplings every `decimation` frames
    wavelengths_m: List[float] = field(default_factory=lambda: list(SCIENCE_WAVELENGTHS_M))


@dataclass
class LowWindConfig:
    enabled: bool = False
    kind: str = "petal"                  # petal | smooth | cooling
    amplitude_m: float = 0.0
    frequency_hz: float = 1.0


@dataclass
class NoiseConfig:
    enabled: bool = True


@dataclass
class GridConfig:
    """A sweep definition (execution setting, not physics; see ristretto_grid.grid.expand).

    ``axes`` is a list; each entry maps one or more config keys to equally long lists of
    values.  The sweep is the product over the entries; the keys inside one entry are
    zipped (stepped together).  ``overrides`` are Hydra overrides applied to every point.
    """
    name: str = "custom"
    axes: List[Any] = field(default_factory=list)
    overrides: List[str] = field(default_factory=list)


@dataclass
class SlurmConfig:
    """dask-jobqueue SLURMCluster settings: one single-threaded worker per job."""
    queue: Optional[str] = None
    account: Optional[str] = None
    cores: int = 1                       # cores reserved per job (the worker runs 1 thread)
    memory: str = "8GB"                  # memory per job
    walltime: str = "04:00:00"
    job_extra_directives: List[str] = field(default_factory=list)
    job_script_prologue: List[str] = field(default_factory=list)
    local_directory: Optional[str] = None
    log_directory: Optional[str] = None
    interface: Optional[str] = None
    python: Optional[str] = None


@dataclass
class ClusterConfig:
    """Where and how the runs of a sweep execute (execution setting, not physics)."""
    kind: str = "local"                  # local | address | slurm
    n_workers: Optional[int] = None      # local: null = one per core; slurm: number of jobs
    address: Optional[str] = None        # kind=address: tcp://HOST:PORT of a running scheduler
    memory_limit: str = "auto"           # local: per worker
    dashboard_address: Optional[str] = None   # local: e.g. ":8787" (null: no dashboard)
    runner: str = "ristretto_grid.simulate:simulate"   # module:function(config dict) -> record
    prepare: str = "auto"                # auto: <runner module>:prepare_instrument if it exists | none | module:function
    isolation: str = "forkserver"        # each run in a child process: forkserver | spawn | none (in the worker)
    max_attempts: int = 3                # tries of a run whose process died, then stored failed
    run_timeout_s: Optional[float] = None   # a run taking longer is killed and stored failed
    cache_dir: Optional[str] = None      # RISTRETTO_CACHE for the workers (null: the client's)
    slurm: SlurmConfig = field(default_factory=SlurmConfig)


@dataclass
class RunConfig:
    condition: ConditionConfig = field(default_factory=ConditionConfig)
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)
    fidelity: FidelityConfig = field(default_factory=FidelityConfig)
    xao: XaoConfig = field(default_factory=XaoConfig)
    dm: DMConfig = field(default_factory=DMConfig)
    piaan: PiaanConfig = field(default_factory=PiaanConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    low_wind: LowWindConfig = field(default_factory=LowWindConfig)
    airmass: float = 1.0
    duration_s: Optional[float] = None   # null: the fidelity's default
    seed: int = 1
    model: str = "e2e"                   # e2e | fourier
    # Execution settings (not physics: excluded from the run identity)
    grid: GridConfig = field(default_factory=GridConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    store: Optional[str] = None


#: Top-level keys that are execution settings, not physics.
EXECUTION_KEYS = ("grid", "cluster", "store")

#: Parts of the config that define the instrument (its calibration is shared).
INSTRUMENT_KEYS = ("fidelity", "dm", "piaan")
INSTRUMENT_XAO_KEYS = ("rwfs", "bwfs", "reconstructor_rcond", "bootstrap_modulation_lod", "bootstrap_modes",
                       "offload_modes")

_registered = False


def register_configs() -> None:
    """Register the schemas with Hydra's ConfigStore (idempotent)."""
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    cs.store(name="run_schema", node=RunConfig)
    cs.store(group="condition", name="condition_schema", node=ConditionConfig)
    cs.store(group="atmosphere", name="atmosphere_schema", node=AtmosphereConfig)
    cs.store(group="fidelity", name="fidelity_schema", node=FidelityConfig)
    cs.store(group="xao", name="xao_schema", node=XaoConfig)
    _registered = True


def conf_dir() -> Path:
    """The Hydra config tree (``conf/`` at the top of the project)."""
    import os

    env = os.environ.get("RISTRETTO_CONF")
    if env:
        return Path(env).resolve()
    here = Path(__file__).resolve().parent
    for cand in (here.parent / "conf", here / "conf"):
        if (cand / "config.yaml").exists():
            return cand
    raise FileNotFoundError(
        "cannot find the config tree conf/ (install the project with `pip install -e .` "
        "from its checkout, or set RISTRETTO_CONF to the conf/ folder)")


def compose(overrides: Optional[List[str]] = None, config_name: str = "config") -> DictConfig:
    """Compose the run config from ``conf/`` with Hydra overrides and validate it.

    Raises :class:`ConfigError` with the offending key for unknown keys, wrong types
    or unphysical values.
    """
    from hydra import compose as hcompose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    register_configs()
    overrides = list(overrides or [])
    gh = GlobalHydra.instance()
    if gh.is_initialized():
        gh.clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = hcompose(config_name=config_name, overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(f"bad configuration: {_short(exc)}") from exc
    validate(cfg)
    return cfg


def _short(exc: BaseException) -> str:
    msg = str(exc).strip()
    # OmegaConf messages carry a "full_key:" line naming the key; keep the message compact.
    lines = [ln for ln in msg.splitlines() if ln.strip()]
    return " | ".join(lines[:4])


def to_plain(cfg: Any) -> dict:
    """Resolved plain-dict copy of a config (what is hashed and sent to workers)."""
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    if isinstance(cfg, dict):
        return _copy_plain(cfg)
    return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)


def _copy_plain(obj: Any) -> Any:
    """Deep copy of plain containers (dict/list/tuple of scalars): ~10x faster than
    copy.deepcopy, which a 10,000-point sweep calls ~5 times per point."""
    if isinstance(obj, dict):
        return {k: _copy_plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_copy_plain(v) for v in obj]
    if isinstance(obj, (str, int, float, bool, type(None))):
        return obj
    return copy.deepcopy(obj)


def as_structured(cfg: Any) -> RunConfig:
    """A :class:`RunConfig` object from a DictConfig or a plain dict."""
    if isinstance(cfg, RunConfig):
        return cfg
    base = OmegaConf.structured(RunConfig)
    plain = to_plain(cfg)
    try:
        merged = OmegaConf.merge(base, plain)
    except OmegaConfBaseException as exc:
        raise ConfigError(f"bad configuration: {_short(exc)}") from exc
    return OmegaConf.to_object(merged)


def _get(cfg: Any, dotted: str) -> Any:
    node = cfg
    for part in dotted.split("."):
        node = node[part] if isinstance(node, dict) else getattr(node, part)
    return node


def validate(cfg: Any) -> None:
    """Raise :class:`ConfigError` for unphysical or unsupported values."""
    c = to_plain(cfg)
    errs: List[str] = []

    def check(key: str, ok: bool, why: str) -> None:
        if not ok:
            errs.append(f"{key}={_get(c, key)!r}: {why}")

    check("condition.seeing_arcsec", c["condition"]["seeing_arcsec"] > 0, "seeing must be > 0 arcsec")
    check("condition.wind_mps", c["condition"]["wind_mps"] >= 0, "wind must be >= 0 m/s")
    check("airmass", c["airmass"] >= 1.0, "airmass must be >= 1")
    check("airmass", c["airmass"] < 5.0, "airmass above 5 (z > 78 deg) is not supported")
    a = c["atmosphere"]
    check("atmosphere.outer_scale_m", a["outer_scale_m"] > 0, "outer scale must be > 0 m")
    n = len(a["heights_m"])
    check("atmosphere.fractions", len(a["fractions"]) == n, f"needs {n} values (one per height)")
    check("atmosphere.fractions", all(f >= 0 for f in a["fractions"]) and sum(a["fractions"]) > 0,
          "fractions must be >= 0 with a positive sum")
    for k in ("speeds_mps", "directions_deg"):
        if a[k] is not None:
            check(f"atmosphere.{k}", len(a[k]) == n, f"needs {n} values (one per height) or null")
    check("atmosphere.subpixel", a["subpixel"] in ("oversampled", "bilinear"), "one of oversampled, bilinear")
    f = c["fidelity"]
    check("fidelity.pupil_px", f["pupil_px"] >= 16, "at least 16 px across the pupil")
    check("fidelity.n_subap", f["n_subap"] >= 4 and f["pupil_px"] % f["n_subap"] == 0,
          "subapertures must divide pupil_px")
    check("fidelity.hodm_actuators", f["hodm_actuators"] >= 4, "at least 4 actuators across")
    check("fidelity.n_modes", f["n_modes"] >= 2, "at least 2 modes")
    check("fidelity.duration_s", f["duration_s"] > 0, "must be > 0 s")
    check("fidelity.reconstructor_dtype", f["reconstructor_dtype"] in ("int16", "float32"), "one of int16, float32")
    x = c["xao"]
    check("xao.rate_hz", x["rate_hz"] > 0, "loop rate must be > 0 Hz")
    check("xao.delay_frames", x["delay_frames"] >= 1, "delay must be >= 1 frame")
    check("xao.gain", x["gain"] >= 0, "gain must be >= 0")
    check("xao.rwfs.type", x["rwfs"]["type"] in ("pyramid", "zernike"), "unknown WFS type (pyramid | zernike)")
    check("xao.bwfs.type", x["bwfs"]["type"] in ("pyramid", "zernike"), "unknown WFS type (pyramid | zernike)")
    check("xao.rwfs.sides", x["rwfs"]["sides"] in (3, 4), "a pyramid has 3 or 4 sides")
    check("xao.rwfs.modulation_lod", x["rwfs"]["modulation_lod"] >= 0, "must be >= 0 lambda/D")
    check("xao.bootstrap_modulation_lod", x["bootstrap_modulation_lod"] >= 0, "must be >= 0 lambda/D")
    check("xao.offload_modes", x["offload_modes"] >= 1, "must be >= 1")
    check("xao.bootstrap_modes", x["bootstrap_modes"] >= 1, "must be >= 1")
    check("xao.bootstrap_s", x["bootstrap_s"] >= 0, "must be >= 0 s")
    check("xao.rwfs_min_optical_gain", 0 <= x["rwfs_min_optical_gain"] < 2, "dimensionless, 0 (off) to < 2")
    check("xao.optical_gain", x["optical_gain"] in ("none", "convolutional"), "one of none, convolutional")
    b = x["bwfs"]
    check("xao.bwfs.last_mode", 1 <= b["first_mode"] <= b["last_mode"] <= f["n_modes"],
          "B-WFS modes must lie within 1..fidelity.n_modes")
    for wk, w in (("xao.rwfs.wavelength_m", x["rwfs"]["wavelength_m"]), ("xao.bwfs.wavelength_m", b["wavelength_m"])):
        check(wk, 300e-9 < w < 5e-6, "wavelength in metres, between 300 nm and 5 um")
    for det in ("xao.rwfs.detector", "xao.bwfs.detector"):
        d = _get(c, det)
        check(det + ".flux_photons_per_ms", d["flux_photons_per_ms"] > 0, "must be > 0")
        check(det + ".duty_cycle", 0 < d["duty_cycle"] <= 1, "must be in (0, 1]")
        check(det + ".excess_noise_factor", d["excess_noise_factor"] >= 1, "must be >= 1")
        check(det + ".read_noise_e", d["read_noise_e"] >= 0, "must be >= 0")
        check(det + ".excess_model", d["excess_model"] in ("gamma", "scaled_poisson"), "one of gamma, scaled_poisson")
    p = c["piaan"]
    check("piaan.wavelengths_m", all(300e-9 < w < 5e-6 for w in p["wavelengths_m"]) and len(p["wavelengths_m"]) > 0,
          "science wavelengths in metres")
    check("piaan.decimation", p["decimation"] >= 1, "must be >= 1")
    if c.get("duration_s") is not None:
        check("duration_s", c["duration_s"] > 0, "must be > 0 s")
    check("model", c["model"] in ("e2e", "fourier"), "one of e2e, fourier")
    if errs:
        raise ConfigError("bad configuration: " + "; ".join(errs))


# --------------------------------------------------------------------------- identity
def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=float)


def flatten(d: Any, prefix: str = "") -> Dict[str, Any]:
    """Nested dict -> {"a.b.c": value} (dotted keys, as in Hydra overrides)."""
    out: Dict[str, Any] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(flatten(v, f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = d
    return out


def physics_dict(cfg: Any) -> dict:
    """The physics of a run: the resolved config without execution settings."""
    c = to_plain(cfg)
    for k in EXECUTION_KEYS:
        c.pop(k, None)
    if c.get("duration_s") is None:
        c["duration_s"] = c["fidelity"]["duration_s"]
    return c


def run_id(cfg: Any) -> str:
    """Identity of a run: hash of its resolved physics config (seed included)."""
    return hashlib.sha256(_canonical(physics_dict(cfg)).encode()).hexdigest()[:16]


def instrument_dict(cfg: Any) -> dict:
    c = to_plain(cfg)
    d = {k: c[k] for k in INSTRUMENT_KEYS}
    d["xao"] = {k: c["xao"][k] for k in INSTRUMENT_XAO_KEYS}
    d["outer_scale_m"] = c["atmosphere"]["outer_scale_m"]   # KL statistics
    return d


def instrument_id(cfg: Any) -> str:
    """Identity of the instrument part of a config (pupil, DMs, KL, WFS, PIAAN)."""
    return hashlib.sha256(_canonical(instrument_dict(cfg)).encode()).hexdigest()[:16]


def duration_s(cfg: Any) -> float:
    c = to_plain(cfg)
    return float(c["duration_s"] if c.get("duration_s") is not None else c["fidelity"]["duration_s"])
