"""The closed-loop frame loop (SPEC section 4): the frame sequence, calling the parts.

The parts live in their own modules and are passed in (:meth:`Loop.from_config` builds those
of a resolved run config): the acquisition sequence (control/sequence.py: bootstrap,
hand-overs, re-lock, divergence; no optics), the controller (control/controllers.py), the
long-exposure accumulators (control/accumulators.py), the optical-gain trackers
(control/optical_gain.py), the atmosphere, the detectors and any disturbances. ``Loop.run`` is
the frame sequence below and nothing else. One time step is one frame at ``xao.rate_hz``; in
frame k:

1. the atmosphere (+ disturbances) gives the turbulent OPD at every wavelength row (R-WFS,
   B-WFS, science), each on its own DAR-shifted footprint; the science rows only in the frames
   whose outputs read them (``fidelity.science_sample_s``, :func:`science_stride`; they feed
   nothing back);
2. the DMs apply the modal command computed ``delay_frames`` frames earlier: HODM (stroke
   clipped, dead actuators stuck) + LODM (linear rise);
3. the sequencer plans the frame (which sensor, ramp, hand-over gates); the R-WFS (the
   modulated bootstrap sensor during an acquisition) and, after the B-WFS hand-over, the B-WFS
   measure the residual; the controller updates the modal state
   c <- (1 - leak) c + G_R R_R s_R + G_B R_B s_B (G: loop gain x ramp x optical-gain
   compensation per mode; the B-WFS owns modes ``first_mode..last_mode``, or with
   ``xao.fusion=weighted`` both sensors' estimates are combined there, control/fusion.py); every
   1 / ``offload_rate_hz`` the HODM's first ``offload_modes`` modes are offloaded to the LODM;
4. the residual RMS at 1600 nm goes to the sequencer (loss of lock -> re-acquisition from a flat
   HODM; divergence -> :class:`Divergence`);
5. the accumulators take the frame: residual statistics and Marechal Strehl, the 730 nm
   long-exposure PSF, the PIAAN couplings (averaged from ``averaging_start_s`` on), and with
   ``record.telemetry`` every ``record.telemetry_every_frames`` frames the telemetry.

Why the acquisition, the gates and the re-acquisition are as they are (measurements):
docs/findings/loop-config.md.
"""
from __future__ import annotations

import inspect
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Optional, Sequence

import numpy as np

from ..config import ConfigLike, RunConfig, resolve, telemetry_mode_indices
from ..optics.atmosphere import Atmosphere
from ..optics.disturbances import build_disturbances
from ..threads import one_blas_thread
from ..wfs.detector import Detector
from .accumulators import (CouplingAccumulator, FocalPlaneAccumulator, Frame, PsfAccumulator, ResidualPsdAccumulator,
                           ResidualStatistics, TelemetryRecorder, TemporalPsdAccumulator)
from .calibration import push_pull_amplitude_m
from .controllers import Controller
from .fitting_floor import LweFloorAccumulator
from .fusion import Fusion
from .ideal_sensor import IdealSensor, calibrated_noise_rms_m
from .laws import make_law
from .optical_gain import OpticalGainTracker
from .sequence import AcquisitionSequencer, FrameEvent, SequenceTiming, averaging_start_s  # noqa: F401
from .telemetry import LodmModalShape

RAD_PER_M_1600 = 2 * np.pi / 1600e-9
#: Interval of the focal-plane samples (PSF and coronagraphic PSF, one wavelength each) [s]
FOCAL_SAMPLE_S = 5e-3


@dataclass
class FrameTimer:
    """Accumulated wall time per part of the frame [s].

    ``parts`` has the keys of SPEC section 10 (atmosphere, dm, rwfs, bwfs, reconstruction,
    control, piaan) and sums to the frame; ``details`` splits some of them further (they overlap
    the parts): ``optical_gain_probes`` (the gates' and the periodic optical-gain probes, in
    control), ``statistics``, ``psf`` and ``focal_plane`` (the accumulators, in control; ``focal_plane``
    includes the residual's spatial PSD), ``telemetry`` (record.telemetry, in control), and
    ``modulated_frames`` (the whole frames run on the modulated bootstrap sensor, with their
    count in ``n_modulated``), ``lwe_floor`` (the LWE fitting floor, in piaan).
    """

    parts: Dict[str, float] = field(default_factory=dict)
    details: Dict[str, float] = field(default_factory=dict)
    frames: int = 0
    n_modulated: int = 0

    def add(self, name: str, dt: float) -> None:
        self.parts[name] = self.parts.get(name, 0.0) + dt

    def add_detail(self, name: str, dt: float) -> None:
        self.details[name] = self.details.get(name, 0.0) + dt

    def breakdown_ms(self) -> Dict[str, float]:
        n = max(self.frames, 1)
        return {k: 1e3 * v / n for k, v in self.parts.items()}


class Divergence(Exception):
    def __init__(self, t_s: float, reason: str):
        super().__init__(reason)
        self.t_s = t_s
        self.reason = reason


@dataclass
class Detectors:
    """The WFS detectors of a run (independent seeded noise streams)."""

    rwfs: Any
    bwfs: Optional[Any] = None
    bootstrap: Optional[Any] = None

    @classmethod
    def from_config(cls, cfg: RunConfig, inst: Any, frame_s: float) -> "Detectors":
        """Detectors of ``cfg`` (``xao.*wfs.detector``, ``noise``), seeded from ``cfg.seed``
        independently of the phase screens."""
        ss_r, ss_b, ss_0 = np.random.SeedSequence(int(cfg.seed), spawn_key=(7919,)).spawn(3)
        n, x = cfg.noise, cfg.xao
        noise_r, noise_b = bool(n.enabled and n.rwfs), bool(n.enabled and n.bwfs)

        def det(wc: Any, ch: Any, ss: Any, noise: bool) -> Any:
            return Detector.from_config(wc.detector, frame_s, np.random.default_rng(ss), noise,
                                        pixels=ch.sensor.valid_index)

        return cls(rwfs=det(x.rwfs, inst.rwfs, ss_r, noise_r),
                   bwfs=det(x.bwfs, inst.bwfs, ss_b, noise_b) if inst.bwfs is not None else None,
                   bootstrap=det(x.rwfs, inst.bootstrap, ss_0, noise_r) if inst.bootstrap is not None else None)


@dataclass
class OpticalGains:
    """Optical-gain trackers of the R-WFS and B-WFS (control/optical_gain.py) and the
    hand-over gates on their mean optical gain (``xao.rwfs_min_optical_gain``,
    ``xao.bwfs.min_optical_gain``; 0 = no gate)."""

    rwfs: Optional[Any] = None
    bwfs: Optional[Any] = None
    rwfs_gate: float = 0.0
    bwfs_gate: float = 0.0

    @classmethod
    def from_config(cls, cfg: RunConfig, inst: Any) -> "OpticalGains":
        x = cfg.xao
        if x.optical_gain == "none" or cfg.ablation.ideal_sensor:   # an ideal sensor has optical gain 1
            return cls()

        def tracker(ch: Any) -> Any:
            # a channel with extra (petal) modes probes its own modes, in its rows' order
            modes, offset = (inst.modes, ch.modes.start) if not ch.extra_modes else (inst.modes[ch.index], 0)
            return OpticalGainTracker(ch.sensor, ch.reconstructor, modes,
                                      push_pull_amplitude_m(ch.wavelength_m, 0.05), ch.n_modes,
                                      mode_offset=offset)

        b = tracker(inst.bwfs) if (x.bwfs.enabled and inst.bwfs is not None) else None
        return cls(rwfs=tracker(inst.rwfs), bwfs=b, rwfs_gate=float(x.rwfs_min_optical_gain),
                   bwfs_gate=float(x.bwfs.min_optical_gain))

    def update(self, residual_m: np.ndarray, rows: Any) -> None:
        self.rwfs.update(residual_m[rows.rwfs])
        if self.bwfs is not None:
            self.bwfs.update(residual_m[rows.bwfs])


@dataclass
class LoopSettings:
    """The loop's own settings of a run config (besides the sequence timing)."""

    rate_hz: float
    offload_every: int             # frames between LODM offloads (0: no LODM)
    offload_gain: float
    piaan_decimation: int
    lag_free: bool = False         # ablation: a frame's command acts on that same frame
    science_every: int = 1         # science outputs every ... frames (fidelity.science_sample_s)
    leak: float = 0.0              # the integrator's leak (xao.leak; the rejection beside the temporal PSDs)
    telemetry_every: int = 0       # frames between telemetry samples (record.telemetry; 0: none)
    telemetry_modes: tuple = ()    # basis indices (0-based) of the telemetry

    @property
    def coupling_every(self) -> int:
        """Frames between PIAAN couplings: ``piaan.decimation`` or the science stride, the larger."""
        return max(self.piaan_decimation, self.science_every)

    @classmethod
    def from_config(cls, cfg: RunConfig, inst: Any) -> "LoopSettings":
        x = cfg.xao
        rate = float(x.rate_hz)
        offload = max(1, int(round(rate / x.offload_rate_hz))) if inst.lodm else 0
        r = cfg.record
        n_petal = int(inst.kl.n_petal)
        tel_modes = tuple(telemetry_mode_indices(r.telemetry_modes, inst.n_modes - n_petal, n_petal)) if r.telemetry else ()
        return cls(rate_hz=rate, offload_every=offload,
                   offload_gain=float(x.offload_gain), piaan_decimation=int(cfg.piaan.decimation),
                   lag_free=bool(cfg.ablation.lag_free), leak=float(x.leak),
                   science_every=science_stride(float(cfg.fidelity.science_sample_s), rate, offload),
                   telemetry_every=int(r.telemetry_every_frames) if r.telemetry else 0, telemetry_modes=tel_modes)


def science_stride(sample_s: float, rate_hz: float, offload_every: int) -> int:
    """Frames between science samples: the largest stride <= ``round(sample_s * rate_hz)`` that
    is coprime with the LODM offload period ``offload_every`` [frames] (0: no LODM), at least 1.

    The residual follows the offload cycle (the HODM releases the offloaded modes as the LODM
    rises), so a stride sharing a factor with the period samples only some of its phases and
    biases the averages; a coprime stride visits every phase equally often (measured bias:
    docs/findings/loop-config.md).
    """
    s = max(1, int(round(sample_s * rate_hz)))
    while s > 1 and offload_every and math.gcd(s, offload_every) != 1:
        s -= 1
    return s


def ideal_sensors(cfg: RunConfig, inst: Any, detectors: "Detectors") -> Dict[str, Any]:
    """The ideal sensors of ``ablation.ideal_sensor`` by channel name (empty when off)."""

    if not cfg.ablation.ideal_sensor:
        return {}
    ss_cal, ss_run = np.random.SeedSequence(int(cfg.seed), spawn_key=(7920,)).spawn(2)
    rng_cal, rng_run = np.random.default_rng(ss_cal), np.random.default_rng(ss_run)
    dtype = str(cfg.fidelity.reconstructor_dtype)
    out = {}
    for ch, det in ((inst.rwfs, detectors.rwfs), (inst.bwfs, detectors.bwfs), (inst.bootstrap, detectors.bootstrap)):
        if ch is None:
            continue
        noisy = bool(cfg.ablation.ideal_sensor_noise and det is not None and det.enabled)
        sigma = calibrated_noise_rms_m(ch, det, rng_cal) if noisy else None
        out[ch.name] = IdealSensor(inst, ch, dtype, sigma, rng_run if noisy else None)
    return out


class Loop:
    """Closed-loop simulation of one run on a built :class:`~ristretto_grid.instrument.Instrument`.

    The parts are passed in (:meth:`from_config` builds those of a run config): the
    ``atmosphere`` (``opd_m(t_s, out) -> (n_rows, N)``), the ``detectors``, the
    ``controller`` (control/controllers.py), the ``optical_gains`` trackers, the
    ``sequencer`` (control/sequence.py) and the ``disturbances`` (objects with
    ``opd_m(t_s) -> (N,) or None``, an achromatic OPD added to every row). ``run()`` returns a
    dict of record values (see :mod:`ristretto_grid.record`). ``observers``: callables
    ``observer(frame)`` given every frame's :class:`~.accumulators.Frame` after the accumulators
    (diagnostics and tests, e.g. tests/control_acceptance.py; they must not modify it).
    """

    def __init__(self, inst: Any, settings: LoopSettings, sequencer: AcquisitionSequencer, atmosphere: Any,
                 detectors: Detectors, controller: Controller, optical_gains: OpticalGains,
                 disturbances: Sequence[Any] = (), timer: Optional[FrameTimer] = None,
                 ideal: Optional[Dict[str, Any]] = None, observers: Sequence[Callable[[Any], None]] = (),
                 fusion: Optional[Fusion] = None, fusion_gains: bool = True):
        self.inst, self.settings, self.seq = inst, settings, sequencer
        self.atm, self.det, self.ctrl, self.og = atmosphere, detectors, controller, optical_gains
        self.disturbances = list(disturbances)
        self.ideal = ideal or {}               # ablation: ideal sensors by channel name
        self.observers = list(observers)
        self.fusion = fusion                   # weighted fusion on the B-WFS modes (None: split)
        self._fusion_gains = bool(fusion_gains)   # fused modes at the weight-blended gain (fixed gains)
        self.timer = timer or FrameTimer()
        self.n_frames = sequencer.timing.n_frames
        self.dt = 1.0 / settings.rate_hz
        # the atmosphere can compute only the sensor rows (a test atmosphere may not)
        try:
            self._atm_rows = "n_rows" in inspect.signature(atmosphere.opd_m).parameters
        except (TypeError, ValueError):     # pragma: no cover - a builtin without a signature
            self._atm_rows = False

    @classmethod
    def from_config(cls, inst: Any, spec: ConfigLike, duration_s: Optional[float] = None, *,
                    atmosphere: Any = None, detectors: Optional[Detectors] = None,
                    controller: Optional[Controller] = None, disturbances: Optional[Sequence[Any]] = None,
                    timer: Optional[FrameTimer] = None) -> "Loop":
        """The loop of the resolved run config ``spec`` (another form is resolved first) on
        ``inst``, over ``duration_s`` (default: the run's); any part given replaces the default.

        Default disturbances: the low-wind effect and vibrations of ``lwe`` / ``vibration``
        (optics/disturbances.py), from their own seeded stream (the turbulence and noise streams
        do not depend on them)."""

        spec = resolve(spec)
        cfg = spec.config
        if duration_s is None:
            duration_s = spec.duration_s
        timing = SequenceTiming.from_config(cfg.xao, duration_s, inst.n_modes, inst.bootstrap is not None,
                                            inst.bwfs is not None)
        settings = LoopSettings.from_config(cfg, inst)
        if atmosphere is None:
            atmosphere = Atmosphere.from_config(cfg.atmosphere, cfg.condition, inst.pupil, inst.wavelengths_m,
                                                duration_s, airmass=cfg.airmass, seed=cfg.seed,
                                                reference_wavelength_m=cfg.xao.rwfs.wavelength_m)
        if detectors is None:
            detectors = Detectors.from_config(cfg, inst, 1.0 / settings.rate_hz)
        if controller is None:
            controller = make_law(cfg.xao, inst.n_modes, inst.bwfs.modes if inst.bwfs is not None else None)
        if disturbances is None:
            rng = np.random.default_rng(np.random.SeedSequence(int(cfg.seed), spawn_key=(7921,)))
            disturbances = build_disturbances(cfg.lwe, cfg.vibration, cfg.xao.rate_hz, inst.pupil, inst.hodm, duration_s, rng)
        return cls(inst, settings, AcquisitionSequencer(timing), atmosphere, detectors, controller,
                   OpticalGains.from_config(cfg, inst), disturbances, timer, ideal_sensors(cfg, inst, detectors),
                   fusion=Fusion.from_config(cfg, inst, detectors), fusion_gains=cfg.xao.gain_mode == "fixed")

    # ------------------------------------------------------------------ one frame's parts
    def _gates(self, res: np.ndarray):
        """The hand-over gates on the residual buffer ``res`` (None: no optical gains measured);
        ``res`` is the loop's one buffer, so they read the current frame's residual."""
        og, rows = self.og, self.inst.rows

        def rwfs_ready() -> bool:              # optical gains at the hand-over (both sensors)
            og.update(res, rows)
            return float(np.mean(og.rwfs.og)) >= og.rwfs_gate

        def bwfs_ready() -> bool:              # hand-over gate on the B-WFS linearity
            og.bwfs.update(res[rows.bwfs])
            return float(np.mean(og.bwfs.og)) >= og.bwfs_gate

        return (rwfs_ready if og.rwfs is not None else None,
                bwfs_ready if (og.bwfs is not None and og.bwfs_gate > 0) else None)

    def _read(self, channel: Any, detector: Any, res: np.ndarray, part: str, skip: int = 0,
              out: Optional[np.ndarray] = None) -> np.ndarray:
        """One sensor: image of its residual row -> detector -> signal -> modal estimate."""
        T, pc = self.timer, time.perf_counter
        t0 = pc()
        if self.ideal:                         # ablation: the modal projection (+ calibrated noise)
            m = self.ideal[channel.name].measure(res[channel.row])
            T.add(part, pc() - t0)
            return m
        s = channel.sensor.signal(detector.read(channel.sensor.image(res[channel.row], windows_only=True)))
        t1 = pc(); T.add(part, t1 - t0)
        m = channel.loop_matrix.matvec(s, start=skip, out=out)
        T.add("reconstruction", pc() - t1)
        return m

    _tel_frame = False           # telemetry sample frame (record.telemetry): _sense keeps the measurements

    def _sense(self, plan: Any, res: np.ndarray) -> None:
        """Fill the controller's inputs of this frame: measurement, gain scale, compensation."""
        inst, m, g = self.inst, self._meas, self._scale
        comp = self._comp
        if plan.modulated:
            ch = inst.bootstrap
            m[:] = 0.0
            m[ch.modes] = self._read(ch, self.det.bootstrap, res, "rwfs")
            if self._tel_frame:
                self._tel_r = (m[ch.modes].copy(), self._all_modes[ch.modes])
            g[:] = 0.0
            g[ch.modes] = plan.ramp
            comp[:] = 1.0
        else:
            ch = inst.rwfs
            # after the hand-over, modes 1..b_hi belong to the B-WFS: their rows are skipped
            b = inst.bwfs.modes if inst.bwfs is not None else None
            fuse = self.fusion is not None and plan.b_active     # weighted fusion reads the R-WFS on every mode
            skip = b.stop if (plan.skip_bwfs_rows and b is not None and b.start == 0 and not fuse) else 0
            m[:] = self._read(ch, self.det.rwfs, res, "rwfs", skip, out=self._m_r)
            if self._tel_frame:                # the skipped rows are not measured
                self._tel_r = (m[skip:].copy(), self._all_modes[skip:])
            g[:] = plan.ramp
            if plan.n_ramp_modes is not None:
                g[plan.n_ramp_modes:] = 0.0
            comp[:] = self.og.rwfs.compensation if self.og.rwfs is not None else 1.0
        if plan.b_active:
            b = inst.bwfs.index                 # its KL modes and the petal modes it measures
            m_b = self._read(inst.bwfs, self.det.bwfs, res, "bwfs")
            if self._tel_frame:
                self._tel_b = (np.array(m_b, copy=True), self._all_modes[b])
            g[b] = 1.0
            comp_b = self.og.bwfs.compensation if self.og.bwfs is not None else 1.0
            if self.fusion is None or plan.modulated:
                m[b] = m_b
                comp[b] = comp_b
            else:                              # weighted: both sensors, compensated, per KL mode
                kl = inst.bwfs.modes
                n_kl = kl.stop - kl.start
                if inst.bwfs.extra_modes:      # petal modes: the B-WFS alone (the pyramid's cross-talk)
                    extra = np.asarray(inst.bwfs.extra_modes, dtype=np.intp)
                    m[extra] = m_b[n_kl:]
                    comp[extra] = comp_b[n_kl:] if np.ndim(comp_b) else comp_b
                    m_b = m_b[:n_kl]
                    comp_b = comp_b[:n_kl] if np.ndim(comp_b) else comp_b
                m_r, comp_r = m[kl].copy(), comp[kl].copy()
                self.fusion.observe(m_r, comp_r, m_b, comp_b, self.ctrl.applied_m()[kl])
                w = self.fusion.combine(m_r, comp_r, m_b, comp_b, m[kl])
                comp[kl] = 1.0
                if self._fusion_gains:
                    self.ctrl.fusion_w_r = w

    # ------------------------------------------------------------------ the frame sequence
    def run(self, progress: Optional[Callable[[int, int], None]] = None) -> Dict[str, Any]:
        """Run every frame and return the record's variables (one BLAS thread: ristretto_grid/threads.py)."""
        with one_blas_thread():
            return self._run(progress)

    def _run(self, progress: Optional[Callable[[int, int], None]]) -> Dict[str, Any]:
        inst, rows, seq, ctrl, s = self.inst, self.inst.rows, self.seq, self.ctrl, self.settings
        pc = time.perf_counter
        N = inst.pupil.n_px ** 2
        w64 = inst.pupil_weights
        res = np.empty((rows.n, N), dtype=np.float32)
        turb = np.empty((rows.n, N), dtype=np.float32)
        self._meas, self._scale, self._comp = np.zeros(inst.n_modes), np.zeros(inst.n_modes), np.ones(inst.n_modes)
        self._m_r = np.zeros(inst.n_modes, dtype=np.float32)
        dms = inst.new_dm_stack()
        last_dm = np.zeros(N, dtype=np.float32)                    # lag-free ablation: the DM shape of k - 1
        stats = ResidualStatistics(inst, s.rate_hz, self.n_frames, s.science_every)
        psf = PsfAccumulator(inst, s.rate_hz)
        couplings = CouplingAccumulator(inst, s.coupling_every) if inst.ifu is not None else None
        focal_every = science_stride(FOCAL_SAMPLE_S, s.rate_hz, s.offload_every)
        focal = FocalPlaneAccumulator(inst, focal_every)
        spsd = ResidualPsdAccumulator(inst, focal_every)
        tpsd = TemporalPsdAccumulator(inst.n_modes, s.rate_hz, n_petal=int(inst.kl.n_petal))
        telem = (TelemetryRecorder(inst, s.telemetry_modes, s.telemetry_every, self.n_frames, self.dt)
                 if s.telemetry_every else None)
        self._all_modes = np.arange(inst.n_modes)
        self._tel_frame, self._tel_r, self._tel_b = False, None, None
        science_users = [a for a in (stats, psf, couplings, focal, spsd) if a is not None]
        floor = LweFloorAccumulator.for_disturbances(inst, self.disturbances, s.coupling_every)   # None: no LWE
        n_sensor = rows.science.start                           # rows before the science rows
        every_frame = s.science_every == 1 or bool(self.observers) or not self._atm_rows
        gates = self._gates(res)
        # the optimized gains' POL needs the LODM's shape in the modes (control/telemetry.py)
        lodm_shape = None
        if inst.lodm is not None and getattr(ctrl, "pol_includes_lodm", False):
            lodm_shape = LodmModalShape(inst.lodm, inst.projection.weighted, self.dt)
        t_wall0 = pc()
        for k in range(self.n_frames):
            T, t = self.timer, k * self.dt
            t0 = pc()
            # the science rows only in the frames whose outputs read them (fidelity.science_sample_s)
            avg = seq.averaging(k)
            science = every_frame or k == self.n_frames - 1 or any(a.wants_science(k, avg) for a in science_users)
            nr = rows.n if science else n_sensor
            atm_opd = self._disturbed_opd(t, turb, None if science else nr)   # 1. turbulence + disturbances [m]
            t1 = pc(); T.add("atmosphere", t1 - t0)
            if telem is not None:                                   #    telemetry: the command of this frame
                self._tel_frame, self._tel_r, self._tel_b = telem.wants(k), None, None
                if not s.lag_free:
                    telem.take_command(k, ctrl.applied_m())
            if s.lag_free:                                          # 2. DMs: the command of frame k - d
                dm_opd, n_clip = last_dm, 0                         #    (lag-free: sense on the last shape)
            else:
                dm_opd, n_clip = dms.opd_m(ctrl.applied_m(), self.dt)
            np.subtract(atm_opd[:nr], dm_opd[None, :], out=res[:nr])
            t2 = pc(); T.add("dm", t2 - t1)
            plan = seq.plan(k, *gates)                               # 3. sensors -> controller
            t3 = pc(); T.add("control", t3 - t2); T.add_detail("optical_gain_probes", t3 - t2)
            self._sense(plan, res)
            t5 = pc()
            if lodm_shape is not None:
                ctrl.set_external_m(lodm_shape.now_m(), lodm_shape.future_m(ctrl.delay_frames))
            ctrl.step(self._meas, self._scale, plan.b_active, self._comp)
            if s.lag_free:                                          # ablation: this command, this frame
                if telem is not None:
                    telem.take_command(k, ctrl.state_m())
                dm_opd, n_clip = dms.opd_m(ctrl.state_m(), self.dt)
                np.copyto(last_dm, dm_opd)
                np.subtract(atm_opd[:nr], dm_opd[None, :], out=res[:nr])
            if s.offload_every and k % s.offload_every == s.offload_every - 1:
                dms.offload(ctrl.state_m(), s.offload_gain)
            if self.og.rwfs is not None and plan.update_optical_gains:
                t_og = pc()
                self.og.update(res, rows)
                T.add_detail("optical_gain_probes", pc() - t_og)
            t6 = pc(); T.add("control", t6 - t5)
            r0 = res[rows.rwfs].astype(np.float64)                  # 4. residual -> sequence, statistics
            mean0 = float(w64 @ r0)
            var0 = float(w64 @ (r0 * r0)) - mean0 * mean0
            event = seq.after_frame(k, math.sqrt(max(var0, 0.0)) * RAD_PER_M_1600)
            if event is FrameEvent.DIVERGED:
                raise Divergence(t, seq.reason)
            if event is FrameEvent.RELOCK:
                ctrl.reset()                                        # HODM flat (the LODM keeps its shape)
            frame = Frame(k, t, res, atm_opd, var0, n_clip, plan.averaging, science)
            stats.add(frame)
            t_psf = pc(); T.add_detail("statistics", t_psf - t6)
            psf.add(frame)
            t_focal = pc()
            focal.add(frame)
            spsd.add(frame)
            tpsd.add(frame, self._meas)
            t_tel = pc()
            if telem is not None and self._tel_frame:
                telem.add(frame, *(self._tel_r or (None, None)), *(self._tel_b or (None, None)))
            t7 = pc(); T.add("control", t7 - t6); T.add_detail("psf", t_focal - t_psf)   # statistics count as control
            T.add_detail("focal_plane", t_tel - t_focal)
            if telem is not None:
                T.add_detail("telemetry", t7 - t_tel)
            if couplings is not None:                               # 5. PIAAN couplings
                couplings.add(frame)
            if floor is not None:                                   #    the LWE fitting floor
                t_fl = pc()
                floor.add(frame)
                T.add_detail("lwe_floor", pc() - t_fl)
            t8 = pc(); T.add("piaan", t8 - t7)
            for ob in self.observers:                               # diagnostics (not timed)
                ob(frame)
            T.frames += 1
            if plan.modulated:
                T.n_modulated += 1
                T.add_detail("modulated_frames", t8 - t0)
            if progress is not None:
                progress(k + 1, self.n_frames)
        self.last_residual_m = res          # residual OPD of the last frame (n_rows, N), for diagnostics
        out = self._result((stats, psf, couplings, floor, focal, spsd, tpsd, telem), pc() - t_wall0)
        if "temporal_psd" in out:                      # the law's rejection beside the measured PSDs
            g = np.where(np.isfinite(out["gain_bwfs"]), out["gain_bwfs"], out["gain_rwfs"])
            out["rejection2"] = tpsd.rejection2(g, ctrl.delay_frames, s.leak)
        return out

    def _disturbed_opd(self, t: float, turb: np.ndarray, n_rows: Optional[int] = None) -> np.ndarray:
        """The atmosphere's OPD rows at ``t`` plus every disturbance's achromatic OPD [m];
        ``n_rows``: only the first ``n_rows`` rows (the others are stale)."""
        atm_opd = self.atm.opd_m(t, out=turb) if n_rows is None else self.atm.opd_m(t, out=turb, n_rows=n_rows)
        nr = atm_opd.shape[0] if n_rows is None else n_rows
        for d in self.disturbances:
            extra = d.opd_m(t)
            if extra is not None:
                if atm_opd is not turb:     # a test atmosphere may return its own array: keep it intact
                    np.copyto(turb, atm_opd)
                    atm_opd = turb
                atm_opd[:nr] += extra[None, :]
        return atm_opd

    def _result(self, accumulators: Sequence[Any], wall_s: float) -> Dict[str, Any]:
        """The record values of the run: the accumulators', the sequence's, the final gains."""
        inst, seq, ctrl = self.inst, self.seq, self.ctrl
        out: Dict[str, Any] = {}
        for acc in accumulators:
            if acc is not None:
                out.update(acc.result())
        out["gain_rwfs"] = np.array(ctrl.gains, dtype=float)
        gb = np.full(inst.n_modes, np.nan)
        if inst.bwfs is not None and len(ctrl.gains_b) == inst.bwfs.modes.stop - inst.bwfs.modes.start:
            gb[inst.bwfs.modes] = ctrl.gains_b
            if inst.bwfs.extra_modes:                 # the petal modes it measures keep the loop gain
                gb[list(inst.bwfs.extra_modes)] = ctrl.gains[list(inst.bwfs.extra_modes)]
        out["gain_bwfs"] = gb
        out.update({"n_relocks": seq.n_relocks, "t_bwfs_switch_s": seq.t_bwfs_switch_s,
                    "rwfs_modulated_fraction": seq.modulated_fraction, "t_end_s": self.n_frames * self.dt,
                    "t_converged_s": seq.timing.conv_s, "ms_per_frame": 1e3 * wall_s / self.n_frames,
                    "wall_s": wall_s})
        return out
