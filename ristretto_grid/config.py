"""Configuration schema of a run: dataclasses registered with Hydra's ConfigStore.

The YAML tree in ``conf/`` fills these schemas; because every group is backed by a
dataclass, a misspelled key or a value of the wrong type fails at composition with
a message naming the key.  Physical values are SI unless the name says otherwise
(``seeing_arcsec``, ``rate_hz``, ``wind_mps``).

Public API
----------
``compose(overrides)``     -> validated :class:`omegaconf.DictConfig` (structured)
``resolve(config)``        -> :class:`RunSpec`: the run config validated and normalised once (a
                              frozen :class:`RunConfig` with its ids and duration); what a run reads
``to_plain(cfg)``          -> plain ``dict`` (what is hashed, stored and sent to workers)
``as_structured(cfg)``     -> :class:`RunConfig`
``validate(cfg)``          -> raises :class:`ConfigError` on unphysical values
``run_id(cfg)``            -> hash of the physics of a run (seed included)
``instrument_id(cfg)``     -> hash of the parts that define the calibration
``memory_estimate(cfg)``   -> peak resident bytes of a run, by term (:func:`check_memory` refuses
                              one that exceeds the machine or ``cluster.memory_limit``)

A run config takes interpolations between its keys and the pure resolvers
(:data:`PURE_RESOLVERS`) only; an environment-dependent one (``${oc.env:...}``, ``${now:...}``)
is refused (:func:`check_resolvers` says why).

Every function here takes any form of a run config (DictConfig, plain dict, RunConfig or
RunSpec); on a RunSpec they return what it holds, without converting anything.
"""
from __future__ import annotations

import contextlib
import contextvars
import copy
import dataclasses
import difflib
import functools
import hashlib
import json
import os
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple, Union

from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

ARCSEC_RAD = 4.84813681109536e-06

#: Science wavelengths of SPEC section 1 [m].
SCIENCE_WAVELENGTHS_M = [620e-9, 675e-9, 730e-9, 785e-9, 840e-9]


class ConfigError(ValueError):
    """A configuration value is out of its physical or allowed range."""


class MemoryEstimateError(ConfigError):
    """A run whose :func:`memory_estimate` (``need`` bytes) exceeds the memory available;
    ``key`` is the setting named first (``fidelity.pupil_px=9600``)."""

    def __init__(self, message: str, key: str, need: float) -> None:
        super().__init__(message)
        self.key, self.need = key, need


class _Schema:
    """Base of the schema dataclasses: an instance is read-only once :func:`freeze` has walked
    it (the config of a resolved run), so no part of a run can change what another part reads."""

    _frozen: ClassVar[bool] = False

    def __setattr__(self, name: str, value: Any) -> None:
        if self._frozen:
            raise AttributeError(f"{type(self).__name__}.{name}: the config of a resolved run is read-only "
                                 "(derive a variant with dataclasses.replace)")
        object.__setattr__(self, name, value)

    def __delattr__(self, name: str) -> None:
        if self._frozen:
            raise AttributeError(f"{type(self).__name__}.{name}: the config of a resolved run is read-only")
        object.__delattr__(self, name)


# --------------------------------------------------------------------------- schema
@dataclass
class ConditionConfig(_Schema):
    name: str = "p50"   # condition label (conf/condition/: p10 | p25 | p50 | p75 | p90)
    seeing_arcsec: float = 0.76   # zenith seeing at 500 nm
    wind_mps: float = 9.5         # 5/3-moment effective wind of the profile
    ground_wind_mps: Optional[float] = None   # speed of the lowest layer [m/s] after the wind scaling (null: scaled with the others)


@dataclass
class WindProfileConfig(_Schema):
    """A reference profile whose winds are interpolated at each height of a profile that has none."""
    heights_m: List[float] = MISSING   # layer heights of the reference profile [m]
    fractions: List[float] = MISSING   # Cn2 fraction of each reference layer
    speeds_mps: List[float] = MISSING   # wind speed of each reference layer [m/s]
    directions_deg: List[float] = MISSING   # wind direction of each reference layer [deg]


@dataclass
class AtmosphereConfig(_Schema):
    # The profile itself (heights, fractions, winds) comes from conf/atmosphere/*.yaml only.
    name: str = MISSING   # profile label (conf/atmosphere/: paranal10 | paranal9)
    enabled: bool = True   # false: no turbulence (disturbances and detector noise remain)
    outer_scale_m: float = 20.0   # von Karman outer scale L0 [m]
    heights_m: List[float] = MISSING   # layer heights above the site [m]
    fractions: List[float] = MISSING   # Cn2 fraction of each layer (sum 1)
    # null: the winds of ``wind_reference`` interpolated at each height (SPEC section 1)
    speeds_mps: Optional[List[float]] = MISSING
    directions_deg: Optional[List[float]] = MISSING   # wind direction of each layer [deg]
    wind_reference: Optional[WindProfileConfig] = None
    # site conditions for the refractive index (Ciddor 1996)
    pressure_hpa: float = 744.0
    temperature_c: float = 10.0   # site air temperature [degC]
    relative_humidity: float = 0.15   # site relative humidity (0-1)
    co2_ppm: float = 450.0   # CO2 content of the air [ppm]
    parallactic_angle_deg: float = 0.0   # direction of the DAR pupil shift in the pupil plane
    chromatic_shift: bool = True          # per-wavelength layer footprints (DAR)
    # the OPD of each wavelength scales with the air refractivity n(lambda) - 1 (Ciddor, site
    # conditions) relative to the R-WFS wavelength; false: the same OPD at every wavelength
    index_chromatism: bool = True
    density_weighted_height: bool = True  # H_eff(h) = int_0^h rho/rho0, else h
    subpixel: str = "oversampled"         # sub-pixel translation: oversampled (x4 screens + bilinear) | bilinear


@dataclass
class FidelityConfig(_Schema):
    name: str = "quick"   # sampling label (conf/fidelity/: quick | paper)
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
    # sampling interval of the science outputs (PIAAN couplings, Marechal Strehl) [s]: they, and
    # the atmosphere's science-wavelength rows they read, are computed every s frames, s the
    # largest stride <= round(science_sample_s * rate_hz) coprime with the LODM offload period
    # (control/loop.py science_stride; 0: every frame). The sensors and the loop run every frame
    # either way (the science rows do not feed back)
    science_sample_s: float = 0.0


@dataclass
class DetectorConfig(_Schema):
    flux_photons_per_ms: float = 4.1e5   # photons per ms reaching the sensor [photons/ms]
    excess_noise_factor: float = 1.3   # excess noise factor F of the detector (variance x F)
    duty_cycle: float = 0.8   # fraction of a frame the detector integrates
    read_noise_e: float = 0.3   # read noise per pixel [e- RMS]
    # excess noise (variance x F): scaled_poisson = F x Poisson(N / F) (the cheaper one), gamma =
    # gamma-distributed gain per photo-electron
    excess_model: str = "scaled_poisson"


@dataclass
class WFSConfig(_Schema):
    """Optics of a wavefront sensor; every type reads its own fields (SPEC section 3).

    pyramid: ``sides``, ``modulation_lod``, ``modulation_steps``, ``polychromatic``,
    ``n_wavelengths``, ``band_m``; zernike: ``phase_shift_rad``, ``dot_diameter_lod``.
    The R-WFS and the B-WFS have all of them, so either sensor can be either type and the
    end-to-end and Fourier models read the same values.
    """
    type: str = "pyramid"          # pyramid | zernike
    wavelength_m: float = 1600e-9   # sensing wavelength [m]
    band_m: List[float] = field(default_factory=lambda: [1500e-9, 1700e-9])   # sensing band [m] (polychromatic pyramid: sampled by n_wavelengths)
    # pyramid
    sides: int = 3   # faces of the pyramid (3 or 4)
    modulation_lod: float = 0.0    # modulation radius in lambda/D (0: unmodulated)
    modulation_steps: int = 12   # points on the modulation circle
    polychromatic: bool = False   # pyramid sampled at n_wavelengths across band_m instead of wavelength_m only
    n_wavelengths: int = 3         # when polychromatic
    # zernike
    phase_shift_rad: float = 0.39269908169872414   # pi/8
    dot_diameter_lod: float = 1.06   # diameter of the Zernike dot [lambda/D]
    valid_threshold: float = 0.5   # min. illumination of a subaperture for its signals to be used
    detector: DetectorConfig = field(default_factory=DetectorConfig)   # detector of this sensor


@dataclass
class RWFSConfig(WFSConfig):
    pass


@dataclass
class BWFSConfig(WFSConfig):
    enabled: bool = True   # false: no B-WFS (the R-WFS controls every mode)
    type: str = "zernike"
    wavelength_m: float = 925e-9
    band_m: List[float] = field(default_factory=lambda: [850e-9, 1000e-9])
    first_mode: int = 1            # KL modes handed to the B-WFS after t_switch (1-based, inclusive)
    last_mode: int = 100   # last KL mode of the B-WFS (1-based, inclusive)
    gain: float = 0.5   # integrator gain of the B-WFS modes
    # hand-over gate: the B-WFS takes its modes only once its mean optical gain on the residual
    # is >= this (a pi/8 Zernike WFS far in its non-linear regime would destabilise the loop);
    # re-checked every xao.optical_gain_update_s. 0 disables the gate.
    min_optical_gain: float = 0.3
    detector: DetectorConfig = field(default_factory=lambda: DetectorConfig(flux_photons_per_ms=1.3e5))


@dataclass
class XaoConfig(_Schema):
    name: str = "goal"   # loop label (conf/xao/: goal | baseline | minimum)
    rate_hz: float = 4000.0   # loop frame rate [Hz]
    delay_frames: int = 1   # loop delay in frames (1 or 2)
    gain: float = 1.0   # integrator gain of the R-WFS modes
    leak: float = 0.0                    # integrator leak per frame
    t_switch_s: float = 0.1              # R-WFS alone until then, then the B-WFS takes its modes
    # after closing (and after each hand-over to the unmodulated pyramid) the modal gains ramp from
    # gain_ramp_start x gain to the gain over gain_ramp_frames frames; without a modulated
    # bootstrap the number of controlled modes grows from gain_ramp_mode_fraction of them to all
    gain_ramp_frames: int = 40
    gain_ramp_start: float = 0.3         # first gain of the ramp, relative to the gain
    gain_ramp_mode_fraction: float = 0.1   # without a bootstrap: fraction of the modes controlled at first
    # Modulated bootstrap of an unmodulated pyramid R-WFS: for the first bootstrap_s the loop runs on
    # the same pyramid modulated at bootstrap_modulation_lod (first bootstrap_modes modes), then hands
    # over to the unmodulated sensor with its optical gains measured. 0 disables it.
    bootstrap_modulation_lod: float = 5.0
    # capped at fidelity.n_modes: the default is every controlled mode at quick and paper (why all:
    # docs/findings/loop-config.md)
    bootstrap_modes: int = 1200
    bootstrap_s: float = 0.03   # duration of the modulated bootstrap [s]
    # Loss of lock of the unmodulated pyramid: residual above relock_rad_1600 for relock_time_s
    # -> re-acquire from a flat HODM on the modulated sensor for bootstrap_s; the max_relocks-th
    # re-acquisition is final (modulated to the end of the run); 0: no re-acquisition.
    # R-WFS hand-over gate: the loop leaves the modulated bootstrap sensor for the unmodulated one
    # only once the latter's mean optical gain on the residual is >= this (re-checked every
    # optical_gain_update_s; dimensionless, 0 = off, hand over after bootstrap_s). 0.71 keeps
    # p90 / airmass 2 modulated (optical gain 0.64-0.65 at quick, 0.66-0.69 at paper, where the
    # unmodulated pyramid loses its lock) and hands the other paper60 conditions over at the first
    # check (>= 0.73 at quick, >= 0.75 at paper; docs/findings/rwfs-lock.md)
    rwfs_min_optical_gain: float = 0.71
    relock_rad_1600: float = 0.8   # loss of lock: residual RMS phase at 1600 nm [rad] (see the re-acquisition comment above)
    relock_time_s: float = 0.002   # loss of lock: ... held for this long [s]
    max_relocks: int = 10   # re-acquisitions of a run; the last one stays modulated (0: none)
    # optical gains of the pyramid / Zernike WFS measured by modal probes on the closed-loop
    # residual (control/optical_gain.py) and compensated in the modal gains | none
    optical_gain: str = "probes"
    optical_gain_update_s: float = 0.05  # optical gains re-measured every ... [s]
    offload_rate_hz: float = 500.0   # rate of the HODM -> LODM offload [Hz]
    offload_gain: float = 0.3   # integrator gain of the offload
    offload_modes: int = 20              # KL modes offloaded from the HODM to the LODM
    reconstructor_rcond: float = 1e-3    # truncation of the pseudo-inverse (relative singular value)
    divergence_rad_1600: float = 1.0     # residual RMS phase at 1600 nm that counts as diverging
    divergence_time_s: float = 0.01      # ... for longer than this
    petal_modes: int = 0                 # petal modes appended after the KL modes (the HODM's fit of the quadrant pistons, optics/modes.py): 0 or 3
    petal_sensor: str = "bwfs"           # the sensor that measures the petal modes after the hand-over: bwfs | rwfs
    rwfs: RWFSConfig = field(default_factory=RWFSConfig)   # the red (R-WFS) sensor
    bwfs: BWFSConfig = field(default_factory=BWFSConfig)   # the blue (B-WFS) sensor
    # ---- control laws (control/laws.py, control/modal_gains.py, control/predictor.py, fourier/control.py)
    gain_mode: str = "fixed"             # fixed | optimized (per-mode gains from POL telemetry, Gendron & Lena 1994)
    gain_update_s: float = 0.1           # optimized gains: re-optimised every this [s] ...
    gain_window_s: float = 0.1           # ... on the latest this [s] of steady-state POL telemetry
    gain_margin: float = 2.0             # optimized gains <= g_max(delay) / gain_margin (2 = 6 dB gain margin)
    control_settle_s: float = 0.02       # steady loop for this [s] before telemetry is recorded
    controller: str = "integrator"       # integrator | predictive (per-mode POL predictor, integrator fall-back)
    predictor_order: int = 6             # AR order p of the per-mode d-step POL predictor
    predictor_window_s: float = 0.1      # training window [s]
    predictor_update_s: float = 0.1      # re-fit every this [s]
    predictor_regularisation: float = 1e-6   # ridge, relative to the mean regressor power
    predictor_guard_ratio: float = 1.2   # hand a mode back when its prediction error > this x the integrator's
    predictor_guard_tau_s: float = 0.01  # time constant of the guard's running mean [s]
    # ---- the IIR law (xao.controller=iir; control/controllers.py ModalIIR, servo.py): per mode bin
    # C(z) = g prod(1 - zeros / z) / prod(1 - poles / z), g = iir_gain x xao.gain (xao.bwfs.gain on the
    # B-WFS modes); poles [1]: integrator, [1 - leak]: leaky, [1, 1] + a zero: double integrator
    iir_bins: List[int] = field(default_factory=lambda: [1])   # first mode (1-based) of each bin, increasing from 1
    iir_gain: List[float] = field(default_factory=lambda: [1.0])   # per bin: loop-gain multiplier (dimensionless)
    iir_poles: List[List[float]] = field(default_factory=lambda: [[1.0]])   # per bin: real poles of C(z)
    iir_zeros: List[List[float]] = field(default_factory=lambda: [[]])   # per bin: real zeros of C(z)
    # ---- fusion of the two sensors on the B-WFS modes (control/fusion.py)
    # split: the B-WFS alone on its modes after the hand-over; weighted: there, the per-mode
    # inverse-variance combination of both sensors' compensated estimates
    fusion: str = "split"                # split | weighted
    fusion_exclude_rwfs: List[int] = field(default_factory=list)   # weighted: 1-based modes without the R-WFS (a known bias)
    fusion_exclude_bwfs: List[int] = field(default_factory=list)   # weighted: 1-based modes without the B-WFS (a known bias)
    # ---- the sensors' photons and the R-WFS band (config.derive_sensor_keys): the beam splitter
    # sends flux_split of the two detectors' summed flux_photons_per_ms to the R-WFS, the rest to the
    # B-WFS; rwfs_band_m sets xao.rwfs.wavelength_m = centre and xao.rwfs.band_m = centre -/+ width / 2
    flux_split: Optional[float] = None   # fraction of the photons to the R-WFS, in (0, 1); null: each detector's own flux
    rwfs_band_m: Optional[List[float]] = None   # R-WFS band [centre, width] [m]; null: xao.rwfs.wavelength_m, band_m as given


@dataclass
class DMConfig(_Schema):
    hodm_coupling: float = 0.15          # influence of an actuator at its neighbour
    hodm_stroke_m: float = 3.5e-6        # surface stroke (commands clipped to +-stroke/2)
    hodm_min_illumination: float = 0.1   # actuators kept: >= this fraction of the IF volume on the pupil; 0.1 keeps those up to about one pitch outside the edge, which fit the rim as well as the interior (0.3 fits it 3.7x worse, and the unmodulated pyramid loses its lock there at paper fidelity: docs/findings/rwfs-lock.md)
    hodm_dynamics: bool = False   # second-order actuator dynamics of the HODM (false: instantaneous)
    hodm_resonance_hz: float = 4000.0   # HODM actuator resonance with hodm_dynamics [Hz]
    hodm_damping: float = 0.99   # HODM damping ratio with hodm_dynamics
    dead_actuators: List[int] = field(default_factory=list)   # indices of dead HODM actuators
    lodm_enabled: bool = True   # false: no LODM and no offload
    lodm_coupling: float = 0.3   # influence of an LODM actuator at its neighbour
    lodm_stroke_m: float = 40e-6   # LODM surface stroke [m]
    lodm_rise_time_s: float = 1e-3   # LODM linear rise time [s]
    # dead HODM actuators besides dead_actuators: n_dead_random drawn (seeded by dead_seed) among the
    # active actuators centred on the illuminated pupil; all dead ones stuck at dead_value_m (surface)
    n_dead_random: int = 0
    dead_seed: int = 0   # seed of the random dead actuators
    dead_value_m: float = 0.0   # surface of every dead actuator [m]


@dataclass
class PiaanConfig(_Schema):
    enabled: bool = True   # false: no PIAAN and no fiber couplings
    n_nulls: int = 3   # nulls of the PIAA apodisation
    null_positions_lod: List[float] = field(default_factory=lambda: [1.8, 2.05, 2.35])   # radii of the nulls [lambda/D at lambda0_m]
    gaussian_width: float = 1.0          # Gaussian width of the apodisation in units of the pupil radius
    fiber_separation_lod: float = 2.0    # at lambda0
    lambda0_m: float = 730e-9   # design wavelength of the PIAAN [m]
    planet_separation_lod: Optional[float] = None   # null: planet centred on each outer fiber
    # couplings every `decimation` frames. Caution: a stride sharing a factor with the LODM
    # offload period (rate / xao.offload_rate_hz frames) samples only some phases of the offload
    # cycle and biases rho_star (control/loop.py science_stride); fidelity.science_sample_s picks
    # a coprime stride by itself
    decimation: int = 1
    wavelengths_m: List[float] = field(default_factory=lambda: list(SCIENCE_WAVELENGTHS_M))   # science wavelengths of the couplings [m]


@dataclass
class NoiseConfig(_Schema):
    """Photon, excess and read noise of the WFS detectors (SPEC section 3)."""
    enabled: bool = True     # all sensors (false: none, whatever the per-sensor switches say)
    rwfs: bool = True        # the R-WFS (and its modulated bootstrap sensor)
    bwfs: bool = True        # the B-WFS


@dataclass
class AblationConfig(_Schema):
    """Error-budget switches of the end-to-end model (each removes one term; docs/howto/error-budget.md).

    ``ideal_sensor``: every sensor's measurement is the modal projection of the residual OPD at
    its own wavelength row (no WFS optics: no non-linearity, no optical gain, no aliasing; the
    optical-gain compensation is off); ``ideal_sensor_noise`` adds to it Gaussian noise of the
    real sensor's calibrated per-mode variance (detector and reconstructor, on a flat wavefront).
    ``lag_free``: the command computed from a frame's measurement acts on that same frame (no
    servo lag; the integrator's own response remains).
    """
    ideal_sensor: bool = False
    ideal_sensor_noise: bool = False
    lag_free: bool = False


@dataclass
class RecordConfig(_Schema):
    """What a run's record holds beyond its standard variables.

    ``telemetry``: the loop's subsampled telemetry (control/accumulators.py
    :class:`TelemetryRecorder`): every ``telemetry_every_frames`` frames of the whole run, the
    modal residual at the R-WFS wavelength, the HODM command applied in that frame, the LODM's
    shape, the R-WFS and B-WFS modal measurements, in the modes of ``telemetry_modes``
    (``record.telemetry_*`` variables along ``telemetry_time`` [s] and ``telemetry_mode``).
    """
    telemetry: bool = False   # store the loop's subsampled telemetry (off: no telemetry variables)
    telemetry_every_frames: int = 10   # frames between telemetry samples (>= 1)
    # modes of the telemetry: "a-b" (1-based KL range, inclusive), "a" (one mode) or "petal" (the
    # petal modes when xao.petal_modes > 0; ignored without them), in any combination
    telemetry_modes: List[str] = field(default_factory=lambda: ["1-100", "petal"])


@dataclass
class LweModeConfig(_Schema):
    """One low-wind-effect mode (SPEC section 5; model and units in optics/lwe.py).

    ``kind``: petal (piston / tip / tilt of the selected quadrants), smooth (the HODM's
    least-squares fit of that petal pattern) or cooling (a step across each selected spider
    decaying over ``lwe.cooling_width_m``). Each selected coefficient (quadrant x term, or
    spider) is an independent stationary random process of RMS ``amplitude_m`` [m OPD] and
    corner frequency ``correlation_hz`` [Hz] (``lwe.temporal_order`` 1: first-order Gauss-Markov,
    autocorrelation exp(-2 pi f_c |tau|); 2: critically damped second order,
    (1 + 2 pi f_c |tau|) exp(-2 pi f_c |tau|)), drawn from its stationary distribution at t = 0; ``static``: the
    coefficients are fixed at ``amplitude_m`` x ``weights`` (default weight 1 each).
    """
    kind: str = "petal"                  # petal | smooth | cooling
    amplitude_m: float = 100e-9          # coefficient RMS (static: value) [m OPD], <= 1 um
    correlation_hz: float = 2.0          # f_c [Hz] (SPEC: 1-10 Hz)
    quadrants: List[int] = field(default_factory=lambda: [0, 1, 2, 3])   # petal / smooth: pupil.segments index
    terms: List[str] = field(default_factory=lambda: ["piston"])         # petal / smooth: piston | tip | tilt
    spiders: List[int] = field(default_factory=lambda: [0, 1, 2, 3])     # cooling: optics.lwe.vlt_spiders index
    static: bool = False
    weights: Optional[List[float]] = None   # static: one per coefficient (quadrant-major, then term; or spider)


@dataclass
class LweConfig(_Schema):
    """Low-wind effect (SPEC section 5): up to 3 modes at once (optics/lwe.py)."""
    name: str = "disabled"   # LWE label (conf/lwe/: disabled | petal | smooth | cooling)
    enabled: bool = False   # false: no low-wind effect
    modes: List[LweModeConfig] = field(default_factory=list)   # the LWE modes (LweModeConfig each)
    cooling_width_m: float = 0.2         # e-folding width of the local-cooling decay [m] (inf: petal piston; YAML .inf)
    amplitude_m: Optional[float] = None  # RMS (static: value) [m OPD] of every mode, in place of modes[].amplitude_m (null: each mode's own)
    temporal_order: int = 1              # time model of the random coefficients: 1 Gauss-Markov (PSD f^-2 above correlation_hz), 2 critically damped (f^-4; smooth, optics/lwe.py)


@dataclass
class VibrationPeakConfig(_Schema):
    """A resonance of the vibration PSD (optics/vibration.py): damped oscillator, Lorentzian near f0."""
    frequency_hz: float = 20.0           # f0 [Hz]
    damping: float = 0.05                # zeta (FWHM ~ 2 zeta f0)
    rms_m: float = 10e-9                 # RMS of each mode's coefficient [m OPD RMS over the pupil]
    modes: List[int] = field(default_factory=lambda: [2, 3])   # Noll indices (2 tip x, 3 tilt y)


@dataclass
class VibrationConfig(_Schema):
    """Vibrations (SPEC section 5): modal time series drawn from a PSD (optics/vibration.py)."""
    enabled: bool = False   # false: no vibrations
    peaks: List[VibrationPeakConfig] = field(default_factory=list)   # resonances of the vibration PSD (VibrationPeakConfig each)
    # optional tabulated one-sided PSD: text file, columns frequency [Hz] and PSD [m^2/Hz]
    # (coefficient OPD RMS^2 per Hz), applied to each of psd_file_modes; its content is NOT in the run
    # identity (name files by content)
    psd_file: Optional[str] = None
    psd_file_modes: List[int] = field(default_factory=lambda: [2, 3])   # Noll indices psd_file applies to


@dataclass
class GridConfig(_Schema):
    """A sweep definition (execution setting, not physics; see ristretto_grid.grid.expand).

    ``axes`` is a list; each entry maps one or more config keys to equally long lists of
    values.  The sweep is the product over the entries; the keys inside one entry are
    zipped (stepped together).  ``overrides`` are Hydra overrides applied to every point.
    """
    name: str = "custom"   # grid label (conf/grid/)
    axes: List[Any] = field(default_factory=list)   # list of {key: [values]} entries; product over entries, keys of one entry zipped
    overrides: List[str] = field(default_factory=list)   # Hydra overrides applied to every point


@dataclass
class SlurmConfig(_Schema):
    """dask-jobqueue SLURMCluster settings: one single-threaded worker per job."""
    queue: Optional[str] = None   # SLURM partition (sbatch -p)
    account: Optional[str] = None   # SLURM account (sbatch -A)
    cores: int = 1                       # cores reserved per job (the worker runs 1 thread)
    memory: str = "8GB"                  # memory per job
    walltime: str = "04:00:00"   # wall-time limit of a job (HH:MM:SS)
    job_extra_directives: List[str] = field(default_factory=list)   # extra #SBATCH lines
    job_script_prologue: List[str] = field(default_factory=list)   # shell lines run in a job before the worker starts
    local_directory: Optional[str] = None   # worker scratch folder on the node
    log_directory: Optional[str] = None   # folder of the job logs
    interface: Optional[str] = None   # network interface of the workers (e.g. ib0, lo)
    python: Optional[str] = None   # Python of the jobs (null: the client's sys.executable)
    wait_s: float = 900.0                # no worker joined after this long: the sweep fails (exit 4)


@dataclass
class ClusterConfig(_Schema):
    """Where and how the runs of a sweep execute (execution setting, not physics)."""
    kind: str = "local"                  # local | address | slurm
    n_workers: Optional[int] = None      # local: null = one per core; slurm: number of jobs
    address: Optional[str] = None        # kind=address: tcp://HOST:PORT of a running scheduler
    connect_timeout_s: float = 30.0      # kind=address: a scheduler that does not answer within it is an error (exit 4)
    tls_ca_file: Optional[str] = None    # kind=address with TLS: the cluster's CA certificate (PEM)
    tls_cert: Optional[str] = None       # kind=address with TLS: this client's certificate (PEM), signed by that CA
    tls_key: Optional[str] = None        # kind=address with TLS: its private key (PEM; null: inside tls_cert)
    memory_limit: str = "auto"           # resident memory of each run's process: auto (the worker's) | 2GB | 0.25 | none
    dashboard_address: Optional[str] = None   # local: e.g. ":8787" (null: no dashboard)
    runner: str = "ristretto_grid.simulate:simulate"   # module:function(config dict) -> record
    prepare: str = "auto"                # auto: <runner module>:prepare_instrument if it exists | none | module:function
    # each run in a child process: forkserver | spawn | none (in the worker, with the nanny's
    # allocator setting: grid/isolation.py)
    isolation: str = "forkserver"
    max_attempts: int = 3                # tries of a run whose process died, then stored failed
    run_timeout_s: Optional[float] = None   # a run taking longer is killed and stored failed
    cache_dir: Optional[str] = None      # RISTRETTO_CACHE for the workers (null: the client's)
    slurm: SlurmConfig = field(default_factory=SlurmConfig)


def cluster_config(cluster: Union[ClusterConfig, Mapping[str, Any]]) -> ClusterConfig:
    """The cluster block as a read-only :class:`ClusterConfig`: a mapping is merged over the
    schema (its defaults filled, its types checked); a ClusterConfig is returned as it is."""
    if isinstance(cluster, ClusterConfig):
        return cluster
    try:
        merged = OmegaConf.merge(OmegaConf.structured(ClusterConfig), cluster)
    except OmegaConfBaseException as exc:
        raise ConfigError(f"bad configuration: cluster: {_short(exc)}") from exc
    return freeze(OmegaConf.to_object(merged))


@dataclass
class RunConfig(_Schema):
    condition: ConditionConfig = field(default_factory=ConditionConfig)   # seeing condition
    atmosphere: AtmosphereConfig = field(default_factory=AtmosphereConfig)   # turbulence profile and air
    fidelity: FidelityConfig = field(default_factory=FidelityConfig)   # sampling of the simulation
    xao: XaoConfig = field(default_factory=XaoConfig)   # the XAO loop
    dm: DMConfig = field(default_factory=DMConfig)   # the two deformable mirrors
    piaan: PiaanConfig = field(default_factory=PiaanConfig)   # the PIAA-Nuller and its fibers
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    ablation: AblationConfig = field(default_factory=AblationConfig)
    lwe: LweConfig = field(default_factory=LweConfig)
    vibration: VibrationConfig = field(default_factory=VibrationConfig)
    record: RecordConfig = field(default_factory=RecordConfig)   # optional record contents (telemetry)
    airmass: float = 1.0   # airmass of the observation (>= 1)
    duration_s: Optional[float] = None   # null: the fidelity's default
    seed: int = 1   # seed of every random stream of the run (turbulence, noise, LWE)
    model: str = "e2e"                   # e2e | fourier
    # Execution settings (not physics: excluded from the run identity)
    grid: GridConfig = field(default_factory=GridConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    store: Optional[str] = None   # results store of a sweep (null: results/<grid>-<date>.zarr)


#: Top-level keys that are execution settings, not physics.
EXECUTION_KEYS = ("grid", "cluster", "store")

#: Parts of the config that define the instrument (its calibration is shared).
INSTRUMENT_KEYS = ("fidelity", "dm", "piaan")
#: fidelity keys of the frame loop, not of the instrument (its optics and calibration)
LOOP_FIDELITY_KEYS = ("science_sample_s",)
INSTRUMENT_XAO_KEYS = ("rwfs", "bwfs", "reconstructor_rcond", "bootstrap_modulation_lod", "bootstrap_modes",
                       "offload_modes", "rwfs_band_m", "petal_modes", "petal_sensor")

_registered = False


def register_configs() -> None:
    """Register the schemas with Hydra's ConfigStore (idempotent)."""
    global _registered
    if _registered:
        return
    from hydra.core.config_store import ConfigStore   # local: Hydra is needed to compose only (workers get plain dicts)

    cs = ConfigStore.instance()
    cs.store(name="run_schema", node=RunConfig)
    cs.store(group="condition", name="condition_schema", node=ConditionConfig)
    cs.store(group="atmosphere", name="atmosphere_schema", node=AtmosphereConfig)
    cs.store(group="fidelity", name="fidelity_schema", node=FidelityConfig)
    cs.store(group="xao", name="xao_schema", node=XaoConfig)
    _registered = True


def conf_dir() -> Path:
    """The Hydra config tree (``conf/`` at the top of the project)."""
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

    Raises :class:`ConfigError` with the offending key for unknown keys (``+key=value``
    included: the schema is closed), wrong types or unphysical values; the message lists
    every option of a config group and suggests the closest key of a misspelled one.
    """
    from hydra import compose as hcompose, initialize_config_dir   # local: Hydra is needed to compose only
    from hydra.core.global_hydra import GlobalHydra   # local: as above
    from hydra.errors import HydraException   # local: as above

    register_configs()
    overrides = list(overrides or [])
    gh = GlobalHydra.instance()
    if gh.is_initialized():
        gh.clear()
    try:
        with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
            cfg = hcompose(config_name=config_name, overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(f"bad configuration: {_short(exc, overrides)}") from exc
    raw = OmegaConf.to_container(cfg, resolve=False)
    check_resolvers(raw)
    try:
        plain = to_plain(cfg)
    except OmegaConfBaseException as exc:
        raise ConfigError(f"bad configuration: {_interpolation_error(exc, raw)}") from exc
    if config_name == "config":
        unknown = sorted(set(flatten(plain)) - set(schema_keys()))
        if unknown:
            raise ConfigError("bad configuration: " + "; ".join(
                f"unknown key {k}{_did_you_mean(k, schema_keys())}" for k in unknown))
    _validate_plain(plain)
    return cfg


# --------------------------------------------------------------------------- interpolations
#: Resolvers a run config may use: pure functions of their arguments and of the config itself.
#: Every other one is refused (below), including any registered later, whose purity is unknown.
PURE_RESOLVERS = frozenset({"oc.create", "oc.decode", "oc.deprecated", "oc.dict.keys", "oc.dict.values",
                            "oc.select"})

#: Why the resolvers that OmegaConf and Hydra register, and that are not pure, are refused.
ENVIRONMENT_RESOLVERS = {
    "oc.env": "reads an environment variable",
    "now": "reads the clock",
    "hydra": "reads Hydra's runtime state (working directory, job, overrides)",
    "python_version": "reads the Python version",
}

#: Keys whose values never enter a run's identity nor its record, where any resolver may be
#: used (``store=${oc.env:SCRATCH}/a.zarr``, ``cluster.cache_dir=${oc.env:HOME}/cache``).
RESOLVER_FREE_KEYS = ("store", "cluster")

_RESOLVER_CALL = re.compile(r"(?<!\\)\$\{\s*([^\s:{}]+?)\s*:")


def impure_resolvers(text: str) -> List[str]:
    """Names of the resolvers called in ``text`` that are not :data:`PURE_RESOLVERS`
    (``"${oc.decode:${oc.env:X}}"`` -> ``["oc.env"]``); a plain interpolation between config
    keys (``${xao.rate_hz}``) calls none."""
    if "${" not in text:
        return []
    return [n for n in _RESOLVER_CALL.findall(text) if n not in PURE_RESOLVERS]


def _resolver_free(key: str) -> bool:
    return any(key == k or key.startswith(k + ".") for k in RESOLVER_FREE_KEYS)


def check_override_value(key: str, value: Any) -> None:
    """ConfigError for the value of an override of ``key`` (as Hydra's parser gives it: a
    sweep's items are escaped in the override text, not in the value) that calls an
    environment-dependent resolver (see :func:`check_resolvers`)."""
    if not _resolver_free(key.lstrip("+~")):
        check_resolvers(value, key.lstrip("+~") + ".")


def check_resolvers(container: Any, prefix: str = "") -> None:
    """ConfigError for a string of a run config (an unresolved container, or a plain config)
    that calls a resolver other than :data:`PURE_RESOLVERS`.

    Refused rather than resolved: a run's identity is the hash of its resolved config, so a
    value read from the environment would give the same command a different run id on another
    machine or account (and record that environment in the store), and ``${now:...}`` a new
    one at every call; the value itself, written on the command line, gives neither."""
    if isinstance(container, dict):
        for k, v in container.items():
            key = f"{prefix}{k}"
            if not _resolver_free(key):
                check_resolvers(v, key + ".")
    elif isinstance(container, list):
        for i, v in enumerate(container):
            check_resolvers(v, f"{prefix[:-1]}[{i}].")
    elif isinstance(container, str):
        _refuse(f"{prefix[:-1]}={container}", container)


def _refuse(where: str, text: str) -> None:
    bad = impure_resolvers(text)
    if bad:
        name = bad[0]
        why = ENVIRONMENT_RESOLVERS.get(name, "is not known to be a pure function of the config")
        raise ConfigError(f"bad configuration: {where}: the resolver {name} {why}, which would make the run "
                          "id depend on the machine, the account or the time; write the value itself (a run "
                          f"config takes ${{key}} references and the resolvers {', '.join(sorted(PURE_RESOLVERS))})")


def _interpolation_error(exc: BaseException, raw: Any) -> str:
    """One line for an interpolation that does not resolve: the key, its value as written and
    OmegaConf's reason (a missing key, a reference to itself, a value of the wrong type)."""
    text = str(exc).strip()
    fk = re.search(r"full_key: (\S+)", text)
    reason = text.splitlines()[0].strip() if text else type(exc).__name__
    if not fk:
        return f"cannot resolve an interpolation: {reason}"
    key = fk.group(1)
    value = _raw_value(raw, key)
    shown = f"{key}={value}" if isinstance(value, str) else key
    return f"{shown}: cannot resolve the interpolation: {reason}"


def _raw_value(raw: Any, key: str) -> Any:
    node = raw
    for part in re.split(r"\.|(?=\[)", key):
        m = re.fullmatch(r"\[(\d+)\]", part)
        try:
            node = node[int(m.group(1))] if m else node[part]
        except (KeyError, IndexError, TypeError):
            return None
    return node


def schema_keys() -> List[str]:
    """Every dotted key of the run schema (leaves and sections), e.g. ``xao.rwfs.sides``."""
    return list(_schema_keys())


def _dataclass_leaves(cls: Any, prefix: str = "") -> List[str]:
    """Dotted leaf keys of a schema dataclass, descending into (Optional) dataclass fields
    whose default is None (``atmosphere.wind_reference.heights_m``)."""
    out: List[str] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        args = [a for a in typing.get_args(t) if a is not type(None)] if typing.get_origin(t) is typing.Union else [t]
        sub = next((a for a in args if dataclasses.is_dataclass(a)), None)
        if sub is not None:
            out += _dataclass_leaves(sub, f"{prefix}{f.name}.")
        else:
            out.append(prefix + f.name)
    return out


@functools.lru_cache(maxsize=1)
def _schema_keys() -> tuple:
    leaves = list(flatten(OmegaConf.to_container(OmegaConf.structured(RunConfig)))) + _dataclass_leaves(RunConfig)
    keys = set(leaves)
    for k in leaves:
        parts = k.split(".")
        keys.update(".".join(parts[:i]) for i in range(1, len(parts)))
    return tuple(sorted(keys))


def _did_you_mean(word: str, candidates: List[str]) -> str:
    """`` (did you mean X?)`` with the closest candidate (same section first), or ""."""
    parent = word.rsplit(".", 1)[0] + "." if "." in word else ""
    near = [c for c in candidates if c.startswith(parent) and c.count(".") == word.count(".")] or list(candidates)
    best = difflib.get_close_matches(word, near, n=1, cutoff=0.6)
    return f" (did you mean {best[0]}?)" if best else ""


def _group_option_lines(text: str) -> List[str]:
    block = text.split("Available options in", 1)[1].split("Config search path", 1)[0]
    return [ln.strip() for ln in block.splitlines()[1:] if ln.strip()]


def _causes(exc: BaseException) -> List[BaseException]:
    out: List[BaseException] = []
    e: Optional[BaseException] = exc
    while e is not None and e not in out:
        out.append(e)
        e = e.__cause__ or e.__context__
    return out


def _short(exc: BaseException, overrides: Sequence[str] = ()) -> str:
    """One readable message from a Hydra / OmegaConf error: every option of a config group
    (without the internal ``*_schema`` entries), the cause of a failed override (what could
    not be converted to what, with the key), a "did you mean" for a misspelled key, for
    a comma-separated value the command that sweeps it, and for a character that Hydra's
    override grammar reads only in a quoted value (``overrides``: the override strings) the
    quoted form."""
    text = str(exc).strip()
    if "LexerNoViableAltException" in text or "token recognition error" in text:
        quoted = _quoting_hint(text, overrides)
        if quoted:
            return quoted
    m = re.search(r"Could not find '([^']+)/([^']+)'", text)
    if m and "Available options in" in text:
        group, choice = m.groups()
        opts = [o for o in _group_option_lines(text) if not o.endswith("_schema")]
        return (f"{group}={choice}: no {group} named {choice!r} (conf/{group}/{choice}.yaml); "
                f"the options are: {', '.join(opts)}{_did_you_mean(choice, opts)}")
    m = re.match(r"Ambiguous value for argument '(.*)'", text)
    if m:
        arg = m.group(1)
        return (f"{arg}: a comma-separated value is a sweep axis; run it with `ristretto-grid sweep {arg}` "
                f"(or write a list as key=[a,b], a string as key='a,b')")
    chain = _causes(exc)
    for e in chain:
        m = re.match(r"Key '([^']+)' not in '([^']+)'", str(e))
        if m:
            fk = re.search(r"full_key: (\S+)", str(e))
            key = fk.group(1) if fk else m.group(1)
            return f"unknown key {key}{_did_you_mean(key, schema_keys())}"
    for e in chain[1:]:
        lines = [ln.strip() for ln in str(e).strip().splitlines() if ln.strip()]
        if not lines or "$VALUE" in lines[0]:
            continue
        fk = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("full_key:")), None)
        head = text.splitlines()[0]
        head = re.sub(r"^Error merging override ", "", head)
        where = f" (key {fk})" if fk else ""
        return f"{head}{where}" if head == lines[0] else f"{head}: {lines[0]}{where}"
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith(
        ("reference_type=", "object_type="))]
    return " | ".join(lines)


def _quoting_hint(text: str, overrides: Sequence[str]) -> str:
    """For Hydra's lexer error ``text``: the override it names, whose value holds a character
    the override grammar reads only quoted (any non-ASCII one, and some punctuation), and its
    quoted form as a shell passes it; "" when no override is named."""
    m = re.search(r"token recognition error at: '(.+?)'", text)
    first = text.splitlines()[0]
    bad = next((o for o in overrides if "=" in o and first.endswith(o)), None)
    if bad is None and m:
        bad = next((o for o in overrides if "=" in o and m.group(1) in o), None)
    if bad is None:
        return ""
    odd = [c for c in bad if not c.isascii()]
    char = odd[0] if odd else (m.group(1) if m else "")
    key, _, value = bad.partition("=")
    q = "'" if "'" not in value else '"'
    quoted = f"{key}={q}{value}{q}"
    shell = f'"{quoted}"' if q == "'" else f"'{quoted}'"
    what = "non-ASCII characters" if odd else (f"the character {char!r}" if char else "this character")
    return (f"{bad}: Hydra reads a value with {what} only quoted: write {quoted} "
            f"(in a shell: {shell})")


# --------------------------------------------------------------------------- the resolved run
@dataclass(frozen=True)
class RunSpec:
    """A run config normalised once (:func:`resolve`): the read-only structured
    :class:`RunConfig` and the identities every part of a run reads, computed once.

    ``run_id`` / ``instrument_id`` hash the plain form of the config as given (so the store and
    the calibration cache keep their keys); ``duration_s`` is the simulated time (the
    fidelity's default when ``config.duration_s`` is null).
    """

    config: RunConfig
    run_id: str
    instrument_id: str
    duration_s: float
    _plain: dict = field(repr=False, compare=False)   # the plain form the ids hash (to_plain copies it)


#: Every form a run config comes in; :func:`resolve` turns each into a :class:`RunSpec`.
ConfigLike = Union[RunSpec, RunConfig, DictConfig, Mapping[str, Any]]


def resolve(config: ConfigLike) -> RunSpec:
    """Validate ``config`` once and return it normalised (idempotent on a :class:`RunSpec`).

    One conversion to plain (what the ids hash and :func:`validate` checks) and one to the
    structured :class:`RunConfig`, which is then frozen (:func:`freeze`)."""
    if isinstance(config, RunSpec):
        return config
    plain = to_plain(config)
    _validate_plain(plain)
    run = freeze(_structure(plain))
    return RunSpec(config=run, run_id=_hash(physics_dict(plain)), instrument_id=_hash(instrument_dict(plain)),
                   duration_s=_duration(run), _plain=plain)


def freeze(obj: _Schema) -> _Schema:
    """Make a schema instance read-only, in place and all the way down: nested blocks are
    frozen, lists become tuples. Returns ``obj``. :func:`dataclasses.replace` still derives
    a (mutable) variant."""
    for f in dataclasses.fields(obj):
        object.__setattr__(obj, f.name, _frozen_value(getattr(obj, f.name)))
    object.__setattr__(obj, "_frozen", True)
    return obj


def _frozen_value(v: Any) -> Any:
    if isinstance(v, _Schema):
        return freeze(v)
    if isinstance(v, (list, tuple)):
        return tuple(_frozen_value(x) for x in v)
    return v


def to_plain(cfg: ConfigLike) -> dict:
    """Resolved plain-dict copy of a config (what is hashed, stored and sent to workers)."""
    if isinstance(cfg, RunSpec):
        return _copy_plain(cfg._plain)
    if isinstance(cfg, DictConfig):
        return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    if isinstance(cfg, dict):
        return _copy_plain(cfg)
    return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)


def _copy_plain(obj: Any) -> Any:
    """Deep copy of plain containers (dict/list of scalars): much cheaper than copy.deepcopy,
    and a sweep copies every point's config several times."""
    if isinstance(obj, dict):
        return {k: _copy_plain(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_copy_plain(v) for v in obj]
    if isinstance(obj, (str, int, float, bool, type(None))):
        return obj
    return copy.deepcopy(obj)


def as_structured(cfg: ConfigLike) -> RunConfig:
    """The :class:`RunConfig` of any form (the same object for a RunConfig or a RunSpec's)."""
    if isinstance(cfg, RunSpec):
        return cfg.config
    if isinstance(cfg, RunConfig):
        return cfg
    return _structure(to_plain(cfg))


def _structure(plain: dict) -> RunConfig:
    """Plain dict -> RunConfig through the schema (types checked, defaults filled)."""
    try:
        merged = OmegaConf.merge(OmegaConf.structured(RunConfig), plain)
    except OmegaConfBaseException as exc:
        raise ConfigError(f"bad configuration: {_short(exc)}") from exc
    return derive_sensor_keys(OmegaConf.to_object(merged))


def derive_sensor_keys(run: RunConfig) -> RunConfig:
    """Apply ``xao.flux_split`` and ``xao.rwfs_band_m`` to the keys every part reads (in
    place, before freezing; returns ``run``), so the end-to-end loop, the calibration, the
    noise model and the Fourier model all see the same fluxes and R-WFS band.

    ``flux_split = f``: the total ``T`` of the two detectors' ``flux_photons_per_ms`` is split
    ``f T`` to the R-WFS and ``T - f T`` to the B-WFS (photons conserved: the two sum to ``T``).
    ``rwfs_band_m = [c, w]``: ``xao.rwfs.wavelength_m = c``, ``xao.rwfs.band_m = [c - w/2, c + w/2]``.
    """
    x = run.xao
    if x.flux_split is not None:
        dr, db = x.rwfs.detector, x.bwfs.detector
        total = float(dr.flux_photons_per_ms) + float(db.flux_photons_per_ms)
        to_r = float(x.flux_split) * total
        dr.flux_photons_per_ms, db.flux_photons_per_ms = to_r, total - to_r
    if x.rwfs_band_m is not None:
        c, w = float(x.rwfs_band_m[0]), float(x.rwfs_band_m[1])
        x.rwfs.wavelength_m = c
        x.rwfs.band_m = [c - 0.5 * w, c + 0.5 * w]
    return run


def _duration(run: RunConfig) -> float:
    return float(run.duration_s if run.duration_s is not None else run.fidelity.duration_s)


# --------------------------------------------------------------------------- validation
def _get(c: dict, dotted: str) -> Any:
    node = c
    for part in dotted.split("."):
        node = node[part]
    return node


@functools.lru_cache(maxsize=None)
def _schema_fields(cls: type) -> tuple:
    """(name, schema class of a block or of list items or None, default factory) per field."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        t = hints[f.name]
        args = [a for a in typing.get_args(t) if a is not type(None)] if typing.get_origin(t) is Union else [t]
        if typing.get_origin(args[0]) in (list, List):
            args = list(typing.get_args(args[0]))
        sub = next((a for a in args if dataclasses.is_dataclass(a)), None)
        default = f.default_factory if f.default_factory is not dataclasses.MISSING else (lambda v=f.default: v)
        out.append((f.name, sub, default))
    return tuple(out)


def _completed(d: dict, cls: type = None) -> dict:
    """``d`` with the schema default of every missing key (a new dict; ``d`` is not modified):
    the checks read a partial plain config (an older store's) with the schema's defaults."""
    cls = cls or RunConfig
    out = dict(d)
    for name, sub, default in _schema_fields(cls):
        if name not in out:
            v = default()
            out[name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else copy.deepcopy(v)
        elif sub is not None and isinstance(out[name], dict):
            out[name] = _completed(out[name], sub)
        elif sub is not None and isinstance(out[name], list):
            out[name] = [_completed(v, sub) if isinstance(v, dict) else v for v in out[name]]
    return out


def validate(cfg: ConfigLike) -> None:
    """Raise :class:`ConfigError` for unphysical or unsupported values (every error at once)."""
    if not isinstance(cfg, RunSpec):      # a RunSpec was validated when it was resolved
        _validate_plain(to_plain(cfg))


def _validate_plain(plain: dict) -> None:
    check_resolvers(plain)     # a plain string "${...}" is an interpolation again once structured
    c = _completed(plain)
    errs: List[str] = []

    def check(key: str, ok: bool, why: str) -> None:
        if not ok:
            errs.append(f"{key}={_get(c, key)!r}: {why}")

    _check_condition(c, check)
    _check_atmosphere(c["atmosphere"], check)
    _check_fidelity(c["fidelity"], check)
    _check_xao(c["xao"], c["fidelity"]["n_modes"], check)
    _check_piaan(c["piaan"], check)
    _check_model(c, check)
    _check_ablation(c["ablation"], check)
    validate_disturbances(c, check)
    _check_record(c, check)
    check("seed", isinstance(c["seed"], int) and c["seed"] >= 0, "must be an integer >= 0 (numpy SeedSequence entropy)")
    if errs:
        raise ConfigError("bad configuration: " + "; ".join(errs))
    _check_memory(c)


Check = Callable[[str, bool, str], None]


def _check_condition(c: dict, check: Check) -> None:
    """The observing condition: seeing, wind and airmass."""
    cond = c["condition"]
    check("condition.seeing_arcsec", cond["seeing_arcsec"] > 0, "seeing must be > 0 arcsec")
    check("condition.wind_mps", cond["wind_mps"] >= 0, "wind must be >= 0 m/s")
    check("condition.ground_wind_mps", cond["ground_wind_mps"] is None or cond["ground_wind_mps"] >= 0,
          "wind must be >= 0 m/s (null: the profile's, scaled)")
    check("airmass", c["airmass"] >= 1.0, "airmass must be >= 1")
    check("airmass", c["airmass"] < 5.0, "airmass above 5 (z > 78 deg) is not supported")


def _check_atmosphere(a: dict, check: Check) -> None:
    check("atmosphere.outer_scale_m", a["outer_scale_m"] > 0, "outer scale must be > 0 m")
    n = len(a["heights_m"])
    check("atmosphere.fractions", len(a["fractions"]) == n, f"needs {n} values (one per height)")
    check("atmosphere.fractions", all(f >= 0 for f in a["fractions"]) and sum(a["fractions"]) > 0,
          "fractions must be >= 0 with a positive sum")
    for k in ("speeds_mps", "directions_deg"):
        if a[k] is not None:
            check(f"atmosphere.{k}", len(a[k]) == n, f"needs {n} values (one per height) or null")
        else:
            check(f"atmosphere.{k}", a["wind_reference"] is not None,
                  "null needs atmosphere.wind_reference (the profile whose winds are interpolated)")
    check("atmosphere.subpixel", a["subpixel"] in ("oversampled", "bilinear"), "one of oversampled, bilinear")


def _check_fidelity(f: dict, check: Check) -> None:
    check("fidelity.pupil_px", f["pupil_px"] >= 16, "at least 16 px across the pupil")
    check("fidelity.n_subap", f["n_subap"] >= 4 and f["pupil_px"] % f["n_subap"] == 0,
          "subapertures must divide pupil_px")
    check("fidelity.hodm_actuators", f["hodm_actuators"] >= 4, "at least 4 actuators across")
    check("fidelity.n_modes", f["n_modes"] >= 2, "at least 2 modes")
    check("fidelity.duration_s", f["duration_s"] > 0, "must be > 0 s")
    check("fidelity.reconstructor_dtype", f["reconstructor_dtype"] in ("int16", "float32"), "one of int16, float32")
    check("fidelity.science_sample_s", 0 <= f["science_sample_s"] <= 0.1, "between 0 (every frame) and 0.1 s")


def _check_sensor(key: str, wc: dict, check: Check) -> None:
    """The optics of one WFS (``key``: xao.rwfs or xao.bwfs): the fields its type reads."""
    check(f"{key}.type", wc["type"] in ("pyramid", "zernike"), "unknown WFS type (pyramid | zernike)")
    if wc["type"] == "pyramid":
        check(f"{key}.sides", wc["sides"] in (3, 4), "a pyramid has 3 or 4 sides")
        check(f"{key}.modulation_lod", wc["modulation_lod"] >= 0, "must be >= 0 lambda/D")
        check(f"{key}.modulation_steps", wc["modulation_steps"] >= 1, "must be >= 1")
        if wc["polychromatic"]:
            check(f"{key}.n_wavelengths", wc["n_wavelengths"] >= 1, "must be >= 1")
            check(f"{key}.band_m", len(wc["band_m"]) == 2 and 0 < wc["band_m"][0] <= wc["band_m"][1],
                  "[lo, hi] in metres")
    else:
        check(f"{key}.phase_shift_rad", 0 < wc["phase_shift_rad"] < 3.1416, "in (0, pi) rad")
        check(f"{key}.dot_diameter_lod", wc["dot_diameter_lod"] > 0, "must be > 0 lambda/D")
    check(f"{key}.valid_threshold", 0 <= wc["valid_threshold"] <= 1, "a fraction in [0, 1]")


def _check_detector(key: str, d: dict, check: Check) -> None:
    check(key + ".flux_photons_per_ms", d["flux_photons_per_ms"] > 0, "must be > 0")
    check(key + ".duty_cycle", 0 < d["duty_cycle"] <= 1, "must be in (0, 1]")
    check(key + ".excess_noise_factor", d["excess_noise_factor"] >= 1, "must be >= 1")
    check(key + ".read_noise_e", d["read_noise_e"] >= 0, "must be >= 0")
    check(key + ".excess_model", d["excess_model"] in ("gamma", "scaled_poisson"), "one of gamma, scaled_poisson")


def _check_xao(x: dict, n_modes: int, check: Check) -> None:
    """The loop, its sensors (optics, B-WFS modes, wavelengths) and their detectors."""
    check("xao.rate_hz", x["rate_hz"] > 0, "loop rate must be > 0 Hz")
    check("xao.delay_frames", x["delay_frames"] >= 1, "delay must be >= 1 frame")
    check("xao.gain", x["gain"] >= 0, "gain must be >= 0")
    for w in ("rwfs", "bwfs"):
        _check_sensor(f"xao.{w}", x[w], check)
    _check_acquisition(x, check)
    _check_control_law(x, check)
    b = x["bwfs"]
    check("xao.bwfs.last_mode", 1 <= b["first_mode"] <= b["last_mode"] <= n_modes,
          "B-WFS modes must lie within 1..fidelity.n_modes")
    check("xao.petal_modes", x["petal_modes"] in (0, 3), "0 (none) or 3 (the quadrant pistons)")
    check("xao.petal_sensor", x["petal_sensor"] in ("bwfs", "rwfs"), "one of bwfs, rwfs")
    check("xao.petal_sensor", not (x["petal_modes"] and x["petal_sensor"] == "bwfs" and not b["enabled"]),
          "bwfs needs xao.bwfs.enabled=true (or measure the petal modes with the rwfs)")
    for w in ("rwfs", "bwfs"):
        check(f"xao.{w}.wavelength_m", 300e-9 < x[w]["wavelength_m"] < 5e-6,
              "wavelength in metres, between 300 nm and 5 um")
    for w in ("rwfs", "bwfs"):
        _check_detector(f"xao.{w}.detector", x[w]["detector"], check)
    _check_sensor_split(x, check)
    if x["controller"] == "iir":
        check("xao.iir_bins", all(1 <= int(v) <= n_modes for v in x["iir_bins"]), "first modes within 1..fidelity.n_modes")
    check("xao.fusion", x["fusion"] in ("split", "weighted"), "one of split, weighted")
    for w in ("rwfs", "bwfs"):
        check(f"xao.fusion_exclude_{w}", all(int(v) >= 1 for v in x[f"fusion_exclude_{w}"]),
              "1-based modes (only the B-WFS modes are fused: others have no effect)")


def _check_sensor_split(x: dict, check: Check) -> None:
    """``xao.flux_split`` and ``xao.rwfs_band_m`` (:func:`derive_sensor_keys`)."""
    f = x["flux_split"]
    if f is not None:
        check("xao.flux_split", 0 < f < 1, "fraction of the photons sent to the R-WFS, in (0, 1) (null: each detector's flux)")
    band = x["rwfs_band_m"]
    if band is not None:
        ok = len(band) == 2 and 300e-9 < band[0] < 5e-6 and 0 <= band[1] < 2 * band[0]
        check("xao.rwfs_band_m", ok, "[centre, width] in metres: centre between 300 nm and 5 um, 0 <= width < 2 x centre")


def _check_acquisition(x: dict, check: Check) -> None:
    """Bootstrap, offload, gain ramp, leak, B-WFS gain and the optical-gain settings of ``xao``."""
    check("xao.bootstrap_modulation_lod", x["bootstrap_modulation_lod"] >= 0, "must be >= 0 lambda/D")
    check("xao.offload_modes", x["offload_modes"] >= 1, "must be >= 1")
    check("xao.bootstrap_modes", x["bootstrap_modes"] >= 1, "must be >= 1")
    check("xao.bootstrap_s", x["bootstrap_s"] >= 0, "must be >= 0 s")
    check("xao.gain_ramp_frames", x["gain_ramp_frames"] >= 1, "must be >= 1 frame")
    check("xao.gain_ramp_start", 0 < x["gain_ramp_start"] <= 1, "a fraction of the gain in (0, 1]")
    check("xao.gain_ramp_mode_fraction", 0 < x["gain_ramp_mode_fraction"] <= 1, "a fraction of the modes in (0, 1]")
    check("xao.leak", 0 <= x["leak"] < 1, "per frame, in [0, 1)")
    check("xao.bwfs.gain", x["bwfs"]["gain"] >= 0, "gain must be >= 0")
    check("xao.rwfs_min_optical_gain", 0 <= x["rwfs_min_optical_gain"] < 2, "dimensionless, 0 (off) to < 2")
    check("xao.optical_gain", x["optical_gain"] in ("none", "probes"),
          "one of probes (modal probes on the residual, control/optical_gain.py), none"
          + ("; 'convolutional' was the old name of probes" if x["optical_gain"] == "convolutional" else ""))


def _check_control_law(x: dict, check: Check) -> None:
    """The control law of ``xao``: optimized modal gains and the predictor."""
    check("xao.gain_mode", x["gain_mode"] in ("fixed", "optimized"), "one of fixed, optimized")
    check("xao.controller", x["controller"] in ("integrator", "predictive", "iir"), "one of integrator, predictive, iir")
    if x["controller"] == "iir":
        _check_iir(x, check)
    check("xao.gain_update_s", x["gain_update_s"] > 0, "must be > 0 s")
    check("xao.gain_window_s", x["gain_window_s"] * x["rate_hz"] >= 32, "window must hold >= 32 frames")
    check("xao.gain_margin", x["gain_margin"] >= 1, "gain margin factor must be >= 1 (1 = stability limit)")
    check("xao.control_settle_s", x["control_settle_s"] >= 0, "must be >= 0 s")
    check("xao.predictor_order", 1 <= x["predictor_order"] <= 64, "AR order 1..64")
    check("xao.predictor_window_s", x["predictor_window_s"] * x["rate_hz"]
          >= 3 * x["predictor_order"] + x["delay_frames"] + 16, "window too short for the predictor order")
    check("xao.predictor_update_s", x["predictor_update_s"] > 0, "must be > 0 s")
    check("xao.predictor_regularisation", x["predictor_regularisation"] >= 0, "must be >= 0")
    check("xao.predictor_guard_ratio", x["predictor_guard_ratio"] > 0, "must be > 0")
    check("xao.predictor_guard_tau_s", x["predictor_guard_tau_s"] > 0, "must be > 0 s")


def iir_bin_gains(x: Any) -> List[Tuple[int, int, List[float]]]:
    """``(first, end, gains)`` per IIR bin of an ``xao`` block (a plain dict or an
    :class:`XaoConfig`): 0-based modes ``first..end - 1`` and the loop gains the bin's filter
    runs at (``iir_gain x xao.gain``, and ``iir_gain x xao.bwfs.gain`` where the bin holds B-WFS modes);
    ``end`` None: to the last mode."""
    g = (lambda k: x[k]) if isinstance(x, dict) else (lambda k: getattr(x, k))
    b = g("bwfs")
    gb = (lambda k: b[k]) if isinstance(b, dict) else (lambda k: getattr(b, k))
    bins = [int(v) for v in g("iir_bins")]
    out = []
    for i, first in enumerate(bins):
        end = bins[i + 1] - 1 if i + 1 < len(bins) else None
        gains = [float(g("iir_gain")[i]) * float(g("gain"))]
        b_lo, b_hi = int(gb("first_mode")) - 1, int(gb("last_mode"))
        if gb("enabled") and b_lo < (end if end is not None else b_hi) and first - 1 < b_hi:
            gains.append(float(g("iir_gain")[i]) * float(gb("gain")))
        out.append((first - 1, end, gains))
    return out


def _check_iir(x: dict, check: Check) -> None:
    """The IIR law: bins, per-bin filters, and closed-loop stability with the delay (servo.py)."""
    from .servo import iir_closed_loop_poles   # servo is a leaf module (numpy, scipy)

    bins, n = x["iir_bins"], len(x["iir_bins"])
    check("xao.gain_mode", x["gain_mode"] == "fixed", "xao.controller=iir runs its gains as given (fixed)")
    check("xao.leak", x["leak"] == 0, "xao.controller=iir: put the leak in xao.iir_poles (pole 1 - leak)")
    check("xao.iir_bins", n >= 1 and bins[0] == 1 and all(a < b for a, b in zip(bins, bins[1:])),
          "first modes (1-based) of the bins, increasing from 1")
    ok = all(len(x[k]) == n for k in ("iir_gain", "iir_poles", "iir_zeros"))
    check("xao.iir_poles", ok, f"xao.iir_gain, xao.iir_poles, xao.iir_zeros need one entry per bin ({n})")
    if not ok or not (n >= 1 and bins[0] == 1):
        return
    check("xao.iir_gain", all(v > 0 for v in x["iir_gain"]), "gain multipliers must be > 0")
    d = int(x["delay_frames"])
    for i, (first, end, gains) in enumerate(iir_bin_gains(x)):
        for g in gains:
            z = iir_closed_loop_poles(g, x["iir_poles"][i], x["iir_zeros"][i], d)
            r = float(max(abs(complex(v)) for v in z)) if z.size else 0.0
            if not r < 1.0 - 1e-12:
                modes = f"{first + 1}-{end}" if end is not None else f"{first + 1}-"
                check("xao.iir_poles", False, f"bin {i + 1} (modes {modes}) unstable at loop gain {g:g} with "
                      f"delay {d}: closed-loop pole |z| = {r:.4g} >= 1")
                break


def _check_piaan(p: dict, check: Check) -> None:
    check("piaan.wavelengths_m", all(300e-9 < w < 5e-6 for w in p["wavelengths_m"]) and len(p["wavelengths_m"]) > 0,
          "science wavelengths in metres")
    check("piaan.decimation", p["decimation"] >= 1, "must be >= 1")


def _check_model(c: dict, check: Check) -> None:
    """Top-level run settings: the duration and the model."""
    if c["duration_s"] is not None:
        check("duration_s", c["duration_s"] > 0, "must be > 0 s")
    check("model", c["model"] in ("e2e", "fourier"), "one of e2e, fourier")


def _check_ablation(ab: dict, check: Check) -> None:
    check("ablation.ideal_sensor_noise", ab["ideal_sensor"] or not ab["ideal_sensor_noise"],
          "needs ablation.ideal_sensor=true (the noise of the ideal sensor)")


#: Most bytes of a run's telemetry (it is held in memory during the loop and stored per run).
TELEMETRY_MAX_BYTES = 256 * 2 ** 20


def telemetry_mode_indices(spec: Sequence[Any], n_kl: int, n_petal: int) -> List[int]:
    """0-based basis indices of ``record.telemetry_modes`` (sorted, distinct): ``"a-b"`` KL modes
    a..b (1-based, inclusive; clipped to the ``n_kl`` KL modes), ``"a"`` one KL mode, ``"petal"``
    the ``n_petal`` petal modes after the KL modes. ValueError (one line) for an entry that is
    malformed or starts beyond the KL modes."""
    out = set()
    for item in spec:
        text = str(item).strip()
        if text == "petal":
            out.update(range(n_kl, n_kl + int(n_petal)))
            continue
        m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", text)
        if not m:
            raise ValueError(f"{text!r}: a mode 'a', a range 'a-b' (1-based KL modes) or 'petal'")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) else lo
        if not 1 <= lo <= hi or lo > n_kl:
            raise ValueError(f"{text!r}: KL modes must start within 1..{n_kl} (fidelity.n_modes), low to high")
        out.update(range(lo - 1, min(hi, n_kl)))
    return sorted(out)


def telemetry_layout(c: dict) -> Dict[str, int]:
    """Size of a run's telemetry from a completed plain config: ``samples``, ``modes``,
    ``variables`` (float32 arrays of samples x modes) and ``bytes`` (0 when it is off)."""
    r, f, x = c["record"], c["fidelity"], c["xao"]
    if not r["telemetry"]:
        return {"samples": 0, "modes": 0, "variables": 0, "bytes": 0}
    n_modes = len(telemetry_mode_indices(r["telemetry_modes"], int(f["n_modes"]), int(x["petal_modes"])))
    run_s = float(c["duration_s"] if c["duration_s"] is not None else f["duration_s"])
    n_frames = max(1, int(round(run_s * float(x["rate_hz"]))))
    samples = (n_frames - 1) // max(1, int(r["telemetry_every_frames"])) + 1
    variables = 3 + int(bool(c["dm"]["lodm_enabled"])) + int(bool(x["bwfs"]["enabled"]))
    return {"samples": samples, "modes": n_modes, "variables": variables,
            "bytes": 4 * samples * n_modes * variables}


def _check_record(c: dict, check: Check) -> None:
    r = c["record"]
    check("record.telemetry_every_frames", isinstance(r["telemetry_every_frames"], int) and r["telemetry_every_frames"] >= 1,
          "an integer >= 1 (frames between telemetry samples)")
    # the syntax always; the modes against the basis only when the telemetry is on
    n_kl = int(c["fidelity"]["n_modes"]) if r["telemetry"] else 2 ** 62
    try:
        telemetry_mode_indices(r["telemetry_modes"], n_kl, int(c["xao"]["petal_modes"]))
    except ValueError as exc:
        check("record.telemetry_modes", False, str(exc))
        return
    if not r["telemetry"] or not (isinstance(r["telemetry_every_frames"], int) and r["telemetry_every_frames"] >= 1):
        return
    t = telemetry_layout(c)
    check("record.telemetry_every_frames", t["bytes"] <= TELEMETRY_MAX_BYTES,
          f"the telemetry would hold {_fmt_bytes(t['bytes'])} ({t['samples']} samples x {t['modes']} modes x "
          f"{t['variables']} variables, float32), more than the {_fmt_bytes(TELEMETRY_MAX_BYTES)} a run may keep: "
          "raise record.telemetry_every_frames or choose fewer record.telemetry_modes")


# --------------------------------------------------------------------------- memory
#: The runner whose arrays :func:`memory_estimate` counts (another runner is not checked).
SIMULATE_RUNNER = "ristretto_grid.simulate:simulate"
#: Resident memory of a run process before its arrays: Python, numpy, scipy, numba (and its
#: compiled loop kernels), xarray, Hydra, after the imports and a compose.
MEMORY_BASE_BYTES = 300e6
#: Fraction of a (VLT, centrally obstructed) pupil's subapertures that are valid.
VALID_SUBAPERTURE_FRACTION = 0.75
_PUPIL_DIAMETER_M = 8.0


_RUN_MODEL: contextvars.ContextVar[Optional[str]] = contextvars.ContextVar("ristretto_run_model", default=None)


@contextlib.contextmanager
def running_model(model: str) -> Iterator[None]:
    """Within it, the configs validated are run with ``model`` ("e2e" | "fourier") whatever
    their ``model`` key says (the ``fourier`` command evaluates the Fourier model of any
    config): :func:`check_memory` estimates that model."""
    token = _RUN_MODEL.set(model)
    try:
        yield
    finally:
        _RUN_MODEL.reset(token)


def memory_estimate(cfg: ConfigLike, model: Optional[str] = None) -> Dict[str, float]:
    """Peak resident bytes of a run of ``model`` (default: the config's), by term: its
    dominant arrays, each times the copies that coexist at its peak.

    The Fourier model: ``base`` plus ``fourier grid``, ``960 x 4N`` (about 120 float64 arrays
    over its ``(2 n)^2`` frequency grid: the PSD terms per wavelength and their temporaries).

    An end-to-end run (:func:`ristretto_grid.simulate.simulate`, calibration included, from an
    empty cache). ``n = pupil_px``, ``N = n^2``, ``M = n_modes + 3`` (petal modes),
    ``T = duration``, ``v = condition.wind_mps``, ``D = 8 m``, ``k = 4`` (screens oversampled;
    1 bilinear):

    * ``base``: :data:`MEMORY_BASE_BYTES`;
    * ``modal basis``: ``6 M N 4`` (the float64 KL build, the float32 basis, its pupil-weighted
      copy, chunk temporaries);
    * ``KL build``: ``3 A^2 8``, ``A = hodm_actuators^2`` (actuator covariance, eigenvectors);
    * ``interaction matrices``: ``24 S M`` for the R-WFS (interaction matrix, reconstructor and
      its int16 form, of the sensor and of its modulated bootstrap; the pseudo-inverse's
      workspace), ``S = sides x 0.75 n_subap^2`` valid signals of a pyramid (``0.75 n_subap^2``
      of a Zernike sensor); ``16 S_b M_b`` for the B-WFS's modes;
    * ``pupil-plane rows``: ``16 W N``, ``W`` rows per wavelength (science and sensors): OPD
      float32 and complex64 fields;
    * ``pyramid focal planes``: ``32 (pyramid_padding n)^2`` per pyramid sensor (complex64 field,
      FFT workspace, image, modulation);
    * ``phase screens``: ``4 L (k n)^2 (1 + 2 v T / D)`` for the ``L`` layers (each as long as the
      run) plus ``16 b`` for the FFT box of one, ``b = (k n (1 + 2 v T / D) + g)(k n + g)``,
      ``g = k n L0 / D`` (its outer-scale guard).

    Its calibration against measured peak RSS is in ``docs/findings/loop-config.md``;
    ``tests/test_robustness.py`` keeps it within a factor 2."""
    return _memory_terms(_completed(to_plain(cfg)), model)


def _memory_terms(c: dict, model: Optional[str] = None) -> Dict[str, float]:
    """:func:`memory_estimate` of a completed plain config (:func:`_completed`)."""
    f, x, a = c["fidelity"], c["xao"], c["atmosphere"]
    n = int(f["pupil_px"])
    big_n = float(n) * n
    m = int(f["n_modes"]) + 3
    out: Dict[str, float] = {"base": MEMORY_BASE_BYTES}
    if (model or c["model"]) == "fourier":
        out["fourier grid"] = 960.0 * 4 * big_n
        return out
    out["modal basis"] = 6.0 * m * big_n * 4
    out["KL build"] = 3.0 * float(f["hodm_actuators"]) ** 4 * 8

    def signals(w: dict) -> float:
        valid = VALID_SUBAPERTURE_FRACTION * float(f["n_subap"]) ** 2
        return valid * (int(w["sides"]) if w["type"] == "pyramid" else 1)

    def rows(w: dict) -> int:
        return int(w["n_wavelengths"]) if w["type"] == "pyramid" and w["polychromatic"] else 1

    b = x["bwfs"]
    m_b = max(0, int(b["last_mode"]) - int(b["first_mode"]) + 1) if b["enabled"] else 0
    out["interaction matrices"] = 24.0 * signals(x["rwfs"]) * m + 16.0 * signals(b) * m_b
    n_rows = len(c["piaan"]["wavelengths_m"]) + rows(x["rwfs"]) + (rows(b) if b["enabled"] else 0)
    out["pupil-plane rows"] = 16.0 * n_rows * big_n
    n_pyr = (2 if x["rwfs"]["type"] == "pyramid" else 0) + (1 if b["enabled"] and b["type"] == "pyramid" else 0)
    out["pyramid focal planes"] = 32.0 * n_pyr * (float(f["pyramid_padding"]) * n) ** 2
    out["phase screens"] = 0.0
    if a["enabled"]:
        k = 4 if a["subpixel"] == "oversampled" else 1
        run_s = float(c["duration_s"] if c["duration_s"] is not None else f["duration_s"])
        stretch = 1.0 + 2.0 * float(c["condition"]["wind_mps"]) * run_s / _PUPIL_DIAMETER_M
        guard = k * n * float(a["outer_scale_m"]) / _PUPIL_DIAMETER_M
        box = (k * n * stretch + guard) * (k * n + guard)
        out["phase screens"] = 4.0 * len(a["heights_m"]) * (k * n) ** 2 * stretch + 16.0 * box
    tel = telemetry_layout(c)["bytes"]
    if tel:
        out["telemetry"] = 2.0 * tel       # the loop's buffers and the record's copy
    return out


#: The keys that set each term of :func:`memory_estimate` (named when it is refused).
_MEMORY_KEYS = {
    "modal basis": ("fidelity.pupil_px", "fidelity.n_modes"),
    "KL build": ("fidelity.hodm_actuators",),
    "interaction matrices": ("fidelity.n_subap", "fidelity.n_modes"),
    "pupil-plane rows": ("fidelity.pupil_px", "piaan.wavelengths_m"),
    "pyramid focal planes": ("fidelity.pyramid_padding", "fidelity.pupil_px"),
    "phase screens": ("duration_s", "fidelity.pupil_px"),
    "fourier grid": ("fidelity.pupil_px",),
    "telemetry": ("record.telemetry_every_frames", "record.telemetry_modes"),
}


@functools.lru_cache(maxsize=1)
def machine_memory_bytes() -> Optional[int]:
    """Physical memory of this machine, or its cgroup's limit when lower (None if unknown)."""
    try:
        total: Optional[int] = int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        total = None
    for p in ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory/memory.limit_in_bytes"):
        try:
            v = Path(p).read_text().strip()
        except OSError:
            continue
        if v.isdigit() and int(v) > 0:
            total = min(total, int(v)) if total else int(v)
    return total


def parse_memory_limit(value: Any, total: Callable[[], Optional[int]],
                       worker_limit: Optional[int] = None) -> Optional[int]:
    """``cluster.memory_limit`` -> bytes, or None for no limit (ValueError if it does not parse).

    ``auto``: ``worker_limit`` (the Dask worker's memory limit) when known, else none;
    ``none``/``null``/0: none; a float in (0, 1]: that fraction of ``total()`` (the host's
    memory); an integer: bytes; a string with a unit: ``dask.utils.parse_bytes`` (``2GB``)."""
    if value is None or value is False:
        return None
    if isinstance(value, str):
        v = value.strip().lower()
        if v in ("", "none", "null", "0"):
            return None
        if v == "auto":
            return int(worker_limit) if worker_limit else None
        try:
            value = float(v)
        except ValueError:
            from dask.utils import parse_bytes   # local: Dask stays out of the fork server

            n = int(parse_bytes(value))
            if n <= 0:
                raise ValueError(f"memory limit {value!r} must be > 0")
            return n
    f = float(value)
    if f < 0:
        raise ValueError(f"memory limit {value!r} must be >= 0")
    if f == 0:
        return None
    if f <= 1:
        t = total()
        return int(f * t) if t else None
    return int(f)


def _memory_limit_bytes(value: Any, total: Optional[int]) -> Optional[int]:
    """An explicit memory limit in bytes (:func:`parse_memory_limit`), None for auto / none or
    a value that does not parse (the cluster checks report those)."""
    try:
        return parse_memory_limit(value, lambda: total)
    except (ValueError, TypeError):
        return None


def _fmt_bytes(n: float) -> str:
    for unit, scale in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= scale:
            return f"{n / scale:.3g} {unit}"
    return f"{n:.0f} B"


def check_memory(cfg: ConfigLike) -> None:
    """ConfigError, before anything is allocated, for an end-to-end run whose
    :func:`memory_estimate` exceeds this machine's memory (:func:`machine_memory_bytes`), or an
    explicit ``cluster.memory_limit`` (a size or a fraction; ``auto`` and ``none``: the
    machine's). The estimate is that of this simulator (end-to-end or Fourier model, as
    :func:`running_model` or the config's ``model`` says): a run of another
    ``cluster.runner`` (the tests' fakes) is not checked."""
    _check_memory(_completed(to_plain(cfg)))


def _check_memory(c: dict) -> None:
    """:func:`check_memory` of a completed plain config (:func:`_completed`)."""
    if c["cluster"]["runner"] != SIMULATE_RUNNER:
        return
    terms = _memory_terms(c, _RUN_MODEL.get())
    need = sum(terms.values())
    total = machine_memory_bytes()
    limit = _memory_limit_bytes(c["cluster"]["memory_limit"], total)
    if limit:
        avail, what = limit, f"cluster.memory_limit={c['cluster']['memory_limit']}"
    elif c["cluster"]["kind"] == "slurm":      # the runs execute in the jobs, not on this host
        job = c["cluster"]["slurm"]["memory"]
        avail, what = _memory_limit_bytes(job, total), f"a SLURM job (cluster.slurm.memory={job})"
    else:
        avail, what = total, "this machine"
    if not avail or need <= avail:
        return
    top = max((t for t in terms if t != "base"), key=terms.get)
    keys = ", ".join(f"{k}={_get(c, k)!r}" for k in _MEMORY_KEYS[top])
    parts = ", ".join(f"{t} {_fmt_bytes(v)}" for t, v in sorted(terms.items(), key=lambda kv: -kv[1])[:3])
    raise MemoryEstimateError(f"bad configuration: {keys}: a run needs about {_fmt_bytes(need)} of memory ({parts}; "
                      f"config.memory_estimate), more than the {_fmt_bytes(avail)} of {what}: lower "
                      f"{_MEMORY_KEYS[top][0]}", keys.split(", ")[0], need)


# --------------------------------------------------------------------------- identity
def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=float)


def _hash(d: dict) -> str:
    return hashlib.sha256(_canonical(d).encode()).hexdigest()[:16]


def flatten(d: Any, prefix: str = "") -> Dict[str, Any]:
    """Nested dict -> {"a.b.c": value} (dotted keys, as in Hydra overrides)."""
    out: Dict[str, Any] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(flatten(v, f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = d
    return out


def physics_dict(cfg: ConfigLike) -> dict:
    """The physics of a run: the resolved config without execution settings."""
    c = _identity_compat(to_plain(cfg))
    for k in EXECUTION_KEYS:
        c.pop(k, None)
    if "duration_s" not in c or c["duration_s"] is None:
        c["duration_s"] = c["fidelity"]["duration_s"]
    return c


def run_id(cfg: ConfigLike) -> str:
    """Identity of a run: hash of its resolved physics config (seed included)."""
    return cfg.run_id if isinstance(cfg, RunSpec) else _hash(physics_dict(cfg))


def instrument_dict(cfg: ConfigLike) -> dict:
    """The instrument part of a config (what :func:`instrument_id` hashes)."""
    c = _identity_compat(to_plain(cfg))
    d = {k: c[k] for k in INSTRUMENT_KEYS}
    d["fidelity"] = {k: v for k, v in c["fidelity"].items() if k not in LOOP_FIDELITY_KEYS}
    d["xao"] = {k: c["xao"][k] for k in INSTRUMENT_XAO_KEYS if k in c["xao"]}   # a key at its default is dropped
    d["outer_scale_m"] = c["atmosphere"]["outer_scale_m"]   # KL statistics
    return d


def instrument_id(cfg: ConfigLike) -> str:
    """Identity of the instrument part of a config (pupil, DMs, KL, WFS, PIAAN)."""
    return cfg.instrument_id if isinstance(cfg, RunSpec) else _hash(instrument_dict(cfg))


def duration_s(cfg: ConfigLike) -> float:
    """Simulated time of a run [s] (the fidelity's default when ``duration_s`` is null).

    A plain or DictConfig is read as it is, not through the schema: a config stored by an older
    version may hold keys the schema no longer has."""
    if isinstance(cfg, RunSpec):
        return cfg.duration_s
    if isinstance(cfg, RunConfig):
        return _duration(cfg)
    c = to_plain(cfg)
    d = c["duration_s"] if "duration_s" in c else None
    return float(d if d is not None else c["fidelity"]["duration_s"])


#: Blocks that enter the run identity only when enabled (a disabled one changes no run id).
OPTIONAL_BLOCKS = ("lwe", "vibration")
#: Blocks that enter the run identity only when their switch (the value) is on.
OPTIONAL_BLOCK_SWITCHES = {"record": "telemetry"}

#: Keys added after stores existed: at their schema default they are left out of the hash, so
#: the runs that do not use them keep their run ids (and the nightly baseline its matches).
IDENTITY_DEFAULT_KEYS = (("fidelity", "science_sample_s"), ("xao", "flux_split"), ("xao", "rwfs_band_m"),
                         ("xao", "iir_bins"), ("xao", "iir_gain"), ("xao", "iir_poles"), ("xao", "iir_zeros"),
                         ("xao", "fusion"), ("xao", "fusion_exclude_rwfs"), ("xao", "fusion_exclude_bwfs"),
                         ("xao", "petal_modes"), ("xao", "petal_sensor"),
                         ("condition", "ground_wind_mps"), ("lwe", "amplitude_m"),
                         ("lwe", "temporal_order"))


@functools.lru_cache(maxsize=1)
def _identity_defaults() -> Dict[tuple, Any]:
    blocks = {name: default() for name, _, default in _schema_fields(RunConfig)}
    return {(g, k): getattr(blocks[g], k) for g, k in IDENTITY_DEFAULT_KEYS}


def _identity_compat(c: dict) -> dict:
    """The plain config ``c`` as hashed: disabled optional blocks and the keys of
    :data:`IDENTITY_DEFAULT_KEYS` at their default (or absent) dropped (modifies and returns
    ``c``), so a disturbance that is off, or a later key left at its default, changes no run id."""
    for k in OPTIONAL_BLOCKS:
        if k in c and isinstance(c[k], dict) and not ("enabled" in c[k] and c[k]["enabled"]):
            del c[k]
    for k, switch in OPTIONAL_BLOCK_SWITCHES.items():
        if k in c and isinstance(c[k], dict) and not (switch in c[k] and c[k][switch]):
            del c[k]
    for (group, key), default in _identity_defaults().items():
        block = c[group] if group in c else None
        if isinstance(block, dict) and key in block and block[key] == default:
            del block[key]
    return c


# --------------------------------------------------------------------------- disturbances (SPEC section 5)
LWE_KINDS = ("petal", "smooth", "cooling")
LWE_TERMS = ("piston", "tip", "tilt")
LWE_MAX_MODES = 3
LWE_MAX_AMPLITUDE_M = 1e-6
LWE_TEMPORAL_ORDERS = (1, 2)


def _n_lwe_coefficients(m: dict) -> int:
    if m["kind"] == "cooling":
        return len(m["spiders"])
    return len(m["quadrants"]) * len(m["terms"])


def validate_disturbances(c: dict, check: Check) -> None:
    """Checks of the ``lwe``, ``vibration`` and dead-actuator keys of a complete plain config
    (``check(key, ok, why)`` of :func:`validate`)."""
    _check_lwe(c["lwe"], check)
    _check_vibration(c["vibration"], check)
    _check_dead_actuators(c["dm"], int(c["fidelity"]["hodm_actuators"]) ** 2, check)


def _check_lwe(lw: dict, check: Check) -> None:
    modes = lw["modes"] or []
    check("lwe.modes", len(modes) <= LWE_MAX_MODES, f"at most {LWE_MAX_MODES} modes at once (SPEC section 5)")
    check("lwe.modes", not lw["enabled"] or len(modes) >= 1, "lwe.enabled needs at least one mode")
    check("lwe.cooling_width_m", lw["cooling_width_m"] > 0, "the cooling-zone width must be > 0 m (inf: petal piston)")
    check("lwe.amplitude_m", lw["amplitude_m"] is None or 0 <= lw["amplitude_m"] <= LWE_MAX_AMPLITUDE_M,
          "OPD in metres, 0 to 1e-6 (SPEC: up to 1 um), or null (each mode's own)")
    check("lwe.temporal_order", lw["temporal_order"] in LWE_TEMPORAL_ORDERS,
          "1 (first-order Gauss-Markov) or 2 (critically damped second order)")
    for i, m in enumerate(modes):
        where = f"modes[{i}]"
        check("lwe.modes", m["kind"] in LWE_KINDS, f"{where}.kind={m['kind']!r}: one of {', '.join(LWE_KINDS)}")
        check("lwe.modes", 0 <= m["amplitude_m"] <= LWE_MAX_AMPLITUDE_M,
              f"{where}.amplitude_m={m['amplitude_m']!r}: OPD in metres, 0 to 1e-6 (SPEC: up to 1 um)")
        check("lwe.modes", m["correlation_hz"] > 0, f"{where}.correlation_hz={m['correlation_hz']!r}: must be > 0 Hz")
        for key, allowed in (("quadrants", range(4)), ("spiders", range(4)), ("terms", LWE_TERMS)):
            v = list(m[key])
            check("lwe.modes", len(v) >= 1 and len(set(v)) == len(v) and all(x in allowed for x in v),
                  f"{where}.{key}={v!r}: distinct values among {list(allowed)}, at least one")
        if m["weights"] is not None:
            n = _n_lwe_coefficients(m)
            check("lwe.modes", len(m["weights"]) == n,
                  f"{where}.weights: {n} values needed (one per coefficient), got {len(m['weights'])}")


def _check_vibration(v: dict, check: Check) -> None:
    check("vibration.peaks", not v["enabled"] or len(v["peaks"]) > 0 or bool(v["psd_file"]),
          "vibration.enabled needs peaks or a psd_file")
    for i, p in enumerate(v["peaks"]):
        where = f"peaks[{i}]"
        check("vibration.peaks", p["frequency_hz"] > 0, f"{where}.frequency_hz: must be > 0 Hz")
        check("vibration.peaks", 0 < p["damping"] < 1, f"{where}.damping: zeta in (0, 1)")
        check("vibration.peaks", p["rms_m"] >= 0, f"{where}.rms_m: must be >= 0 m")
        check("vibration.peaks", len(p["modes"]) >= 1 and all(j >= 2 for j in p["modes"]),
              f"{where}.modes: Noll indices >= 2 (2 tip, 3 tilt; no piston)")
    check("vibration.psd_file_modes", all(j >= 2 for j in v["psd_file_modes"]), "Noll indices >= 2")
    if v["enabled"] and v["psd_file"]:
        check("vibration.psd_file", Path(v["psd_file"]).is_file(), "no such file")


def _check_dead_actuators(d: dict, n_dev: int, check: Check) -> None:
    check("dm.n_dead_random", d["n_dead_random"] >= 0, "must be >= 0")
    check("dm.dead_actuators", all(0 <= int(a) < n_dev for a in d["dead_actuators"]),
          f"device indices iy * n_across + ix in [0, {n_dev})")
    check("dm.dead_value_m", abs(d["dead_value_m"]) <= 0.5 * d["hodm_stroke_m"],
          "surface stroke [m] within +-dm.hodm_stroke_m / 2")
