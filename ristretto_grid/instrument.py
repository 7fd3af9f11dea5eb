"""The instrument: everything a run needs that does not change during the run.

Pupil, HODM + LODM, KL basis, one :class:`SensorChannel` per wavefront sensor (R-WFS, B-WFS,
and the modulated bootstrap sensor of an unmodulated pyramid R-WFS: sensor optics,
interaction matrix, reconstructor, the loop's copy of it, wavelength, mode range), the PIAAN
fiber IFU, and the small precomputed operators of the frame loop (pupil weights, low-order
filter, modal projection, 730 nm PSF transform). ``Instrument.build(spec)`` builds it from the
instrument blocks of a resolved run config (:class:`ristretto_grid.config.RunSpec`); the
expensive artefacts are cached on disk (``ristretto_grid.cache``) keyed by their inputs, and the
whole object is memoised in the process by the spec's ``instrument_id`` (it is read-only during
runs; the per-run mutable state - DM positions - lives in a :class:`DMStack` made per run).

Every per-wavelength array of a run has the rows of :class:`WavelengthRows`
(``inst.rows``): R-WFS, B-WFS, then the science wavelengths; address them by name
(``res[inst.rows.rwfs]``, ``res[inst.rows.science]``), not by position.
"""
from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Dict, Optional, Tuple

import hcipy
import numpy as np

from . import cache
from .config import ConfigLike, RunConfig, RunSpec, WFSConfig, instrument_dict, resolve
from .control.calibration import calibrate_wfs
from .control.reconstructor import LoopMatrix
from .optics.dm import HODM, LODM
from .optics.coronagraph import FocalPlane
from .optics.modes import kl_basis, low_order_filter
from .optics.pupil import make_pupil
from .piaan import PiaanIFU
from .threads import one_blas_thread
from .wfs.base import pupil_field
from .wfs.factory import make_wfs, optics_dict

_MEMO: "OrderedDict[str, Instrument]" = OrderedDict()
_MEMO_SIZE = 2


# ---------------------------------------------------------------------------- data objects
@dataclass(frozen=True)
class WavelengthRows:
    """The rows of every per-wavelength array of a run (OPD stacks, residuals).

    ``wavelengths_m[rwfs]`` is the R-WFS wavelength, ``wavelengths_m[bwfs]`` the B-WFS one,
    ``wavelengths_m[science]`` the science wavelengths (PIAAN, Strehl) and ``psf`` the
    science row closest to 730 nm (the long-exposure PSF).
    """

    wavelengths_m: Tuple[float, ...]
    rwfs: int
    bwfs: int
    science: slice
    psf: int

    @classmethod
    def for_wavelengths(cls, rwfs_m: float, bwfs_m: float, science_m) -> "WavelengthRows":
        sci = [float(v) for v in science_m]
        psf = 2 + int(np.argmin(np.abs(np.asarray(sci) - 730e-9)))
        return cls(wavelengths_m=(float(rwfs_m), float(bwfs_m), *sci), rwfs=0, bwfs=1,
                   science=slice(2, 2 + len(sci)), psf=psf)

    @property
    def n(self) -> int:
        return len(self.wavelengths_m)

    @property
    def n_science(self) -> int:
        return self.science.stop - self.science.start

    @property
    def science_wavelengths_m(self) -> Tuple[float, ...]:
        return self.wavelengths_m[self.science]


@dataclass
class SensorChannel:
    """One wavefront sensor of the loop with its calibration.

    ``modes`` is the range of KL modes (0-based, into the instrument's basis) that the
    reconstructor estimates, ``extra_modes`` further modes of the basis it estimates too (the
    petal modes measured by the B-WFS; their rows follow those of ``modes``), ``index`` all of
    them (what it writes into a modal vector); ``row`` the row of :class:`WavelengthRows` the
    sensor sees.
    """

    name: str                        # rwfs | bwfs | bootstrap
    sensor: Any                      # wfs.base.IntensityWFS (pyramid or Zernike)
    interaction_matrix: np.ndarray   # D (n_signals, n_modes of the channel) [signal / m OPD RMS]
    reconstructor: np.ndarray        # R (n_modes of the channel, n_signals) [m OPD RMS / signal], float32
    loop_matrix: LoopMatrix          # the frame loop's copy of R (fidelity.reconstructor_dtype)
    wavelength_m: float
    modes: slice
    row: int
    calibration_s: float             # compute time of D and R when they were built [s]
    extra_modes: Tuple[int, ...] = ()   # basis indices estimated after ``modes`` (the B-WFS's petal modes)

    @property
    def index(self) -> Any:
        """The basis indices of the reconstructor's rows (``modes`` itself, a slice, when there are no extra modes)."""
        if not self.extra_modes:
            return self.modes
        return np.r_[np.arange(self.modes.start, self.modes.stop), np.asarray(self.extra_modes, dtype=np.intp)]

    @property
    def n_modes(self) -> int:
        return self.modes.stop - self.modes.start + len(self.extra_modes)


class ModalProjection:
    """KL coefficients [m OPD RMS] of OPD maps (projection with the pupil weights)."""

    def __init__(self, modes: np.ndarray, pupil_weights: np.ndarray, dtype: str):
        self.weighted = modes * pupil_weights[None, :].astype(np.float32)   # (n_modes, N)
        self._loop = LoopMatrix(self.weighted, dtype)

    def coefficients(self, opd_m: np.ndarray) -> np.ndarray:
        return self.weighted @ opd_m.astype(np.float32)

    def coefficients_fast(self, opd_m: np.ndarray) -> np.ndarray:
        """:meth:`coefficients` through the loop's matrix storage (``fidelity.reconstructor_dtype``)."""
        return self._loop.matvec(opd_m)


class Psf730:
    """Instantaneous PSF at 730 nm (the science wavelength closest to it), normalised to the
    unaberrated peak, on a 2x-sampled 8 lambda/D field (``axis_lod``)."""

    def __init__(self, pupil: Any, wavelength_m: float):
        self.pupil = pupil
        lam = float(wavelength_m)
        fg = hcipy.make_focal_grid(q=2, num_airy=8, spatial_resolution=lam / pupil.diameter_m)
        # hcipy's MFT takes the output grid in angular wavenumber: scale the angles by 2 pi / lambda
        self._mft = hcipy.MatrixFourierTransform(pupil.grid, fg.scaled(2 * np.pi / lam))
        self.shape = fg.shape
        self.axis_lod = np.asarray(fg.x).reshape(fg.shape)[0] / (lam / pupil.diameter_m)
        self._amp = np.asarray(pupil.transmission, dtype=np.complex128)
        self._peak = float(np.max(np.abs(self._mft.forward(hcipy.Field(self._amp, pupil.grid))) ** 2))
        # the loop's separable form of the same transform, complex64 (image_fast)
        n = pupil.n_px
        xp = np.asarray(pupil.grid.x).reshape(n, n)[0]                 # pupil x [m] (= y)
        th = np.asarray(fg.x).reshape(fg.shape)[0]                      # focal angle [rad]
        ang = np.exp(-2j * np.pi * np.outer(th, xp) / lam)              # (n_focal, n)
        self._ax = np.ascontiguousarray(ang, dtype=np.complex64)
        self._ax_t = np.ascontiguousarray(ang.T, dtype=np.complex64)
        self._t32 = np.asarray(pupil.transmission, dtype=np.float32)
        e0 = self._ax @ self._t32.reshape(n, n).astype(np.complex64) @ self._ax_t
        self._peak_fast = float(np.max(np.abs(e0) ** 2))

    def image(self, phase_rad: np.ndarray) -> np.ndarray:
        """Reference PSF through hcipy's MatrixFourierTransform."""
        e = hcipy.Field(self._amp * np.exp(1j * phase_rad), self.pupil.grid)
        img = np.abs(np.asarray(self._mft.forward(e))) ** 2 / self._peak
        return img.reshape(self.shape)

    def image_fast(self, phase_rad: np.ndarray) -> np.ndarray:
        """:meth:`image` as two complex64 matrix products (the separable MFT; ~5x cheaper,
        same image to float32 rounding - ``tests/test_instrument.py``)."""
        n = self.pupil.n_px
        e = np.empty((n, n), dtype=np.complex64)
        pupil_field(self._t32, phase_rad, 1.0, e)          # phase [rad]: k = 1
        f = self._ax @ e @ self._ax_t
        return (f.real ** 2 + f.imag ** 2) / np.float32(self._peak_fast)


@dataclass
class LodmOffload:
    """LODM commands [m surface] per unit KL coefficient of the first ``n_modes`` modes."""

    n_modes: int
    commands: np.ndarray             # (n_lodm, n_modes)


class DMStack:
    """Per-run state of the HODM + LODM: modal state -> clipped commands -> OPD, and offload."""

    def __init__(self, inst: "Instrument"):
        self.m2c = inst.m2c
        self.hodm = inst.hodm
        self.lodm = inst.lodm
        self.offload_map = inst.offload
        self.hodm.reset()
        n_px2 = inst.pupil.n_px ** 2
        if self.lodm is not None:
            self.lodm.reset()
            self._lodm_cmd = np.zeros(self.lodm.n_act)
            self._lodm_opd = np.zeros(n_px2, dtype=np.float32)
        self._cmd = np.zeros(self.hodm.n_act, dtype=np.float32)
        self._a32 = np.zeros(inst.n_modes, dtype=np.float32)
        self._opd = np.zeros(n_px2, dtype=np.float32)

    def opd_m(self, modal_state_m: np.ndarray, dt_s: float) -> Tuple[np.ndarray, int]:
        """DM OPD [m] for the modal state (KL coefficients, m OPD RMS) held over one frame,
        and the number of HODM actuators clipped at the stroke."""
        self._a32[:] = modal_state_m
        np.dot(self.m2c, self._a32, out=self._cmd)
        n_clip = self.hodm.step(self._cmd, dt_s)
        opd = self.hodm.opd_m(self.hodm.position_m, out=self._opd)
        if self.lodm is not None:
            self.lodm.step(None, dt_s)
            opd += self.lodm.opd_m(self.lodm.position_m, out=self._lodm_opd)
        return opd, n_clip

    def offload(self, modal_state_m: np.ndarray, gain: float) -> None:
        """Move ``gain`` x the first ``offload_modes`` KL modes of the HODM to the LODM.

        Modal offload: the LODM gets its least-squares fit of those (smooth, low-order) modes, so
        what it adds lies in the space the fast loop controls; the fast loop then releases them
        from the HODM. The LODM follows through its linear rise time.
        """
        if self.lodm is None:
            return
        n = self.offload_map.n_modes
        self._lodm_cmd += gain * (self.offload_map.commands @ modal_state_m[:n])
        self.lodm.step(self._lodm_cmd, 0.0)


# ---------------------------------------------------------------------------- the instrument
class Instrument:
    """Built instrument (see module docstring). Use :meth:`build`."""

    config: Dict[str, Any]           # the instrument part of the config (config.instrument_dict)
    cache_key: str
    calibration_digests: Dict[str, str]   # {cache key: content digest} of the cache entries it was built from
    pupil: Any                       # optics.pupil.Pupil
    hodm: Any                        # optics.dm.HODM
    lodm: Optional[Any]              # optics.dm.LODM or None
    offload: Optional[LodmOffload]
    kl: Any                          # optics.modes.KLBasis
    modes: np.ndarray                # (n_modes, N) float32, unit RMS OPD [m per m]
    m2c: np.ndarray                  # (n_act, n_modes) float32
    pupil_weights: np.ndarray        # (N,) float64, sum 1: every pupil average
    low_order: Any                   # optics.modes.LowOrderFilter (3 cycles per pupil)
    projection: ModalProjection
    rwfs: SensorChannel
    bwfs: Optional[SensorChannel]
    bootstrap: Optional[SensorChannel]
    rows: WavelengthRows
    ifu: Optional[Any]               # piaan.PiaanIFU or None
    psf: Psf730
    focal: FocalPlane                # PSF and perfect-coronagraph PSF at the science wavelengths
    calibration_parts_s: Dict[str, float]

    # ------------------------------------------------------------------ build
    @classmethod
    def build(cls, spec: ConfigLike, use_memo: bool = True) -> "Instrument":
        """The instrument of a resolved run config (any other form is resolved first)."""
        spec = resolve(spec)
        key = spec.instrument_id
        if use_memo and key in _MEMO:
            _MEMO.move_to_end(key)
            return _MEMO[key]
        with one_blas_thread(), cache.recording() as used:   # one thread: ristretto_grid/threads.py
            inst = cls._build(spec)
        inst.cache_key = key
        inst.calibration_digests = dict(used)
        if use_memo:
            _MEMO[key] = inst
            while len(_MEMO) > _MEMO_SIZE:
                _MEMO.popitem(last=False)
        return inst

    @classmethod
    def _build(cls, spec: RunSpec) -> "Instrument":
        cfg = spec.config
        f, x = cfg.fidelity, cfg.xao
        self = cls()
        self.config = instrument_dict(spec)
        self.pupil = pupil = make_pupil(int(f.pupil_px))
        self.hodm = HODM.from_config(cfg.dm, f, pupil, x.rate_hz)
        self.lodm = LODM.from_config(cfg.dm, f, pupil) if cfg.dm.lodm_enabled else None

        kl = kl_basis(pupil, self.hodm, int(f.n_modes), outer_scale_m=float(cfg.atmosphere.outer_scale_m),
                      petal=int(x.petal_modes) > 0)     # petal: the 3 petal modes after the KL modes
        self.kl = kl
        self.modes = np.ascontiguousarray(kl.modes, dtype=np.float32)
        self.m2c = np.ascontiguousarray(kl.m2c, dtype=np.float32)
        # pupil weights of every pupil average: the KL inner product's (transmission), sum 1
        self.pupil_weights = np.asarray(kl.weights, dtype=np.float64) / float(np.sum(kl.weights))
        self.low_order = low_order_filter(pupil, cycles=3)
        self.offload = None
        if self.lodm is not None:
            n_off = min(int(x.offload_modes), self.n_modes)
            self.offload = LodmOffload(n_off, np.ascontiguousarray(
                self.lodm.fit_commands(self.modes[:n_off].astype(np.float64)).T))

        self.rows = WavelengthRows.for_wavelengths(x.rwfs.wavelength_m, x.bwfs.wavelength_m,
                                                   cfg.piaan.wavelengths_m)
        self.calibration_parts_s = {"kl": float(getattr(kl, "build_s", 0.0))}
        self._build_channels(cfg)
        self.ifu = PiaanIFU.from_config(cfg.piaan, pupil) if cfg.piaan.enabled else None
        self.psf = Psf730(pupil, self.rows.wavelengths_m[self.rows.psf])
        self.focal = FocalPlane(pupil, self.rows.science_wavelengths_m)
        self.projection = ModalProjection(self.modes, self.pupil_weights, str(f.reconstructor_dtype))
        return self

    def _build_channels(self, cfg: RunConfig) -> None:
        """The R-WFS, B-WFS and bootstrap :class:`SensorChannel` (calibrated, cached on disk)."""
        f, x = cfg.fidelity, cfg.xao
        rdt = str(f.reconstructor_dtype)
        rcond = float(x.reconstructor_rcond)
        n_sub, pad = int(f.n_subap), int(f.pyramid_padding)

        def channel(name: str, cache_name: str, wc: WFSConfig, modes: slice, row: int, inputs: Dict[str, Any],
                    method: str = "push-pull", extra: Tuple[int, ...] = ()) -> SensorChannel:
            sensor = make_wfs(wc, self.pupil, n_sub, pad)
            lam = float(wc.wavelength_m)
            ch = SensorChannel(name=name, sensor=sensor, interaction_matrix=None, reconstructor=None,
                               loop_matrix=None, wavelength_m=lam, modes=modes, row=row, calibration_s=0.0,
                               extra_modes=tuple(extra))
            cal = calibrate_wfs(cache_name, sensor, self.modes[ch.index], lam, inputs, rcond=rcond, method=method)
            self.calibration_parts_s[name] = float(cal["calibration_s"])
            ch.interaction_matrix, ch.reconstructor = cal["D"], cal["R"]
            ch.loop_matrix, ch.calibration_s = LoopMatrix(cal["R"], rdt), float(cal["calibration_s"])
            return ch

        # calibration depends on the modes (KL key: pupil, DM, L0), the sensor optics and sampling only
        fid = {k: getattr(f, k) for k in ("pupil_px", "n_subap", "pyramid_padding")}
        base = {"kl": self.kl.cache_key, "fidelity": fid, "rwfs": optics_dict(x.rwfs)}
        self.rwfs = channel("rwfs", "rwfs", x.rwfs, slice(0, self.n_modes), self.rows.rwfs, base)
        self.bwfs = None
        if x.bwfs.enabled:
            lo, hi = int(x.bwfs.first_mode) - 1, int(x.bwfs.last_mode)
            petal = tuple(range(*self.kl.petal_slice.indices(self.n_modes))) if x.petal_sensor == "bwfs" else ()
            self.bwfs = channel("bwfs", f"bwfs-{lo}-{hi}" + ("-petal" if petal else ""), x.bwfs, slice(lo, hi),
                                self.rows.bwfs, {**base, "bwfs": optics_dict(x.bwfs), "rwfs": None}, extra=petal)
        # modulated bootstrap sensor of an unmodulated pyramid (see control/sequence.py)
        self.bootstrap = None
        r_boot = float(x.bootstrap_modulation_lod)
        if x.rwfs.type == "pyramid" and float(x.rwfs.modulation_lod) == 0.0 and r_boot > 0:
            wc = dataclasses.replace(x.rwfs, modulation_lod=r_boot,
                                     modulation_steps=int(math.ceil(2 * math.pi * r_boot)))
            n_boot = min(int(x.bootstrap_modes), self.n_modes)
            self.bootstrap = channel("bootstrap", f"rwfs-boot-{r_boot:g}", wc, slice(0, n_boot), self.rows.rwfs,
                                     base, method="linear")

    # ------------------------------------------------------------------ properties
    @property
    def n_modes(self) -> int:
        return self.modes.shape[0]

    @property
    def wavelengths_m(self) -> Tuple[float, ...]:
        return self.rows.wavelengths_m

    @property
    def calibration_s(self) -> float:
        """KL basis + R-WFS + B-WFS compute time [s] (the calibration figure reported); the
        modulated bootstrap sensor's is apart, in ``calibration_parts_s["bootstrap"]``."""
        return sum(v for k, v in self.calibration_parts_s.items() if k != "bootstrap")

    # ------------------------------------------------------------------ per-run helpers
    def new_dm_stack(self) -> DMStack:
        return DMStack(self)

    def low_order_rms_m(self, opd_m: np.ndarray) -> float:
        """RMS [m] of the part of ``opd_m`` within 3 cycles per pupil (piston removed)."""
        return float(self.low_order.rms(opd_m))
