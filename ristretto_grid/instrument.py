"""The instrument: everything a run needs that does not change during the run.

Pupil, HODM + LODM, KL basis, R-WFS and B-WFS optics, their interaction and command
matrices, the PIAAN fiber IFU, and the small precomputed operators of the frame loop
(pupil weights, low-order filter, 730 nm PSF transform). ``Instrument.build(config)``
builds it from the instrument part of a run config; the expensive artefacts are cached on
disk (``ristretto_grid.cache``) keyed by their inputs, and the whole object is memoised in
the process by :func:`ristretto_grid.config.instrument_id` (it is read-only during runs; the
per-run mutable state - DM positions - lives in a :class:`DMStack` made per run).

Wavelength order of every per-wavelength array: ``[R-WFS, B-WFS, science...]``.
"""
from __future__ import annotations

from collections import OrderedDict
from typing import Any, Dict, Tuple

import numpy as np

from .config import as_structured, instrument_dict, instrument_id, to_plain

_MEMO: "OrderedDict[str, Instrument]" = OrderedDict()
_MEMO_SIZE = 2


class DMStack:
    """Per-run state of the HODM + LODM: modal state -> clipped commands -> OPD, and offload."""

    def __init__(self, inst: "Instrument"):
        self.inst = inst
        self.hodm = inst.hodm
        self.lodm = inst.lodm
        self.hodm.reset()
        if self.lodm is not None:
            self.lodm.reset()
            self._lodm_cmd = np.zeros(self.lodm.n_act)
            self._lodm_opd = np.zeros(inst.pupil.n_px ** 2, dtype=np.float32)
        self._cmd = np.zeros(self.hodm.n_act, dtype=np.float32)
        self._a32 = np.zeros(inst.n_modes, dtype=np.float32)
        self._opd = np.zeros(inst.pupil.n_px ** 2, dtype=np.float32)

    def opd_m(self, modal_state_m: np.ndarray, dt_s: float) -> Tuple[np.ndarray, int]:
        """DM OPD [m] for the modal state (KL coefficients, m OPD RMS) held over one frame."""
        self._a32[:] = modal_state_m
        np.dot(self.inst.m2c, self._a32, out=self._cmd)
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
        n = self.inst.n_offload
        self._lodm_cmd += gain * (self.inst.lodm_of_modes @ modal_state_m[:n])
        self.lodm.step(self._lodm_cmd, 0.0)


class Instrument:
    """Built instrument (see module docstring). Use :meth:`build`."""

    def __init__(self) -> None:  # filled by build()
        self.calibration_s = 0.0

    # ------------------------------------------------------------------ build
    @classmethod
    def build(cls, config: Any, use_memo: bool = True) -> "Instrument":
        key = instrument_id(config)
        if use_memo and key in _MEMO:
            _MEMO.move_to_end(key)
            return _MEMO[key]
        inst = cls._build(config)
        inst.cache_key = key
        if use_memo:
            _MEMO[key] = inst
            while len(_MEMO) > _MEMO_SIZE:
                _MEMO.popitem(last=False)
        return inst

    @classmethod
    def _build(cls, config: Any) -> "Instrument":
        from .control.calibration import calibrate_wfs
        from .optics.dm import HODM, LODM
        from .optics.modes import kl_basis, low_order_filter
        from .optics.pupil import make_pupil
        from .piaan import PiaanIFU
        from .wfs.factory import make_wfs

        cfg = as_structured(config)
        f, x = cfg.fidelity, cfg.xao
        self = cls()
        self.config = instrument_dict(config)
        pupil = make_pupil(int(f.pupil_px))
        self.pupil = pupil

        self.hodm = HODM.from_config(cfg, pupil)
        self.lodm = LODM.from_config(cfg, pupil) if cfg.dm.lodm_enabled else None
        self.has_lodm = self.lodm is not None

        kl = kl_basis(pupil, self.hodm, int(f.n_modes), outer_scale_m=float(cfg.atmosphere.outer_scale_m))
        self.kl = kl
        self.modes = np.ascontiguousarray(kl.modes, dtype=np.float32)      # (n_modes, N) unit RMS
        self.m2c = np.ascontiguousarray(kl.m2c, dtype=np.float32)          # (n_act, n_modes)
        self.n_modes = self.modes.shape[0]
        # pupil weights of every pupil average: the KL inner product's (transmission), sum 1
        self.pupil_weights = np.asarray(kl.weights, dtype=np.float64) / float(np.sum(kl.weights))
        self._modes_w = (self.modes * self.pupil_weights[None, :].astype(np.float32))
        self.low_order = low_order_filter(pupil, cycles=3)
        if self.lodm is not None:
            # LODM commands [m surface] per unit KL coefficient of the offloaded modes
            self.n_offload = min(int(x.offload_modes), self.n_modes)
            self.lodm_of_modes = np.ascontiguousarray(
                self.lodm.fit_commands(self.modes[:self.n_offload].astype(np.float64)).T)   # (n_lodm, n_off)

        self.rwfs = make_wfs(x.rwfs, pupil, int(f.n_subap), int(f.pyramid_padding))
        self.rwfs_wavelength_m = float(x.rwfs.wavelength_m)
        self.bwfs = make_wfs(x.bwfs, pupil, int(f.n_subap), int(f.pyramid_padding)) if x.bwfs.enabled else None
        self.bwfs_wavelength_m = float(x.bwfs.wavelength_m)

        def optics(wc: Any) -> Dict[str, Any]:
            d = to_plain(wc)
            for k in ("gain", "detector", "enabled", "first_mode", "last_mode"):
                d.pop(k, None)
            return d

        # calibration depends on the modes (KL key: pupil, DM, L0), the sensor optics and sampling only
        fid = {k: to_plain(f)[k] for k in ("pupil_px", "n_subap", "pyramid_padding")}
        base_inputs = {"kl": kl.cache_key, "fidelity": fid, "rwfs": optics(x.rwfs)}
        cal_r = calibrate_wfs("rwfs", self.rwfs, self.modes, self.rwfs_wavelength_m,
                              base_inputs, rcond=float(x.reconstructor_rcond))
        self.D_r, self.R_r = cal_r["D"], cal_r["R"]
        calib_s = float(cal_r["calibration_s"]) + float(getattr(kl, "build_s", 0.0))
        #: compute time [s] of each calibration artefact when it was built (cached ones: as recorded)
        self.calibration_parts_s = {"kl": float(getattr(kl, "build_s", 0.0)), "rwfs": float(cal_r["calibration_s"])}
        if self.bwfs is not None:
            lo, hi = int(x.bwfs.first_mode) - 1, int(x.bwfs.last_mode)
            cal_b = calibrate_wfs(f"bwfs-{lo}-{hi}", self.bwfs, self.modes[lo:hi], self.bwfs_wavelength_m,
                                  {**base_inputs, "bwfs": optics(x.bwfs), "rwfs": None},
                                  rcond=float(x.reconstructor_rcond))
            self.D_b, self.R_b = cal_b["D"], cal_b["R"]
            calib_s += float(cal_b["calibration_s"])
            self.calibration_parts_s["bwfs"] = float(cal_b["calibration_s"])
        # modulated bootstrap sensor of an unmodulated pyramid (see control/loop.py)
        self.rwfs_boot = None
        r_boot = float(x.bootstrap_modulation_lod)
        if x.rwfs.type == "pyramid" and float(x.rwfs.modulation_lod) == 0.0 and r_boot > 0:
            import copy
            import math

            wc = copy.deepcopy(x.rwfs)
            wc.modulation_lod = r_boot
            wc.modulation_steps = int(math.ceil(2 * math.pi * r_boot))
            self.rwfs_boot = make_wfs(wc, pupil, int(f.n_subap), int(f.pyramid_padding))
            self.n_boot_modes = min(int(x.bootstrap_modes), self.n_modes)
            cal_0 = calibrate_wfs(f"rwfs-boot-{r_boot:g}", self.rwfs_boot, self.modes[:self.n_boot_modes],
                                  self.rwfs_wavelength_m, base_inputs, rcond=float(x.reconstructor_rcond),
                                  method="linear")
            self.R_boot = cal_0["R"]
            self.calibration_parts_s["bootstrap"] = float(cal_0["calibration_s"])
        #: KL basis + R-WFS + B-WFS (the issue's calibration figure); the modulated bootstrap
        #: sensor's matrix is counted apart in calibration_parts_s["bootstrap"]
        self.calibration_s = calib_s
        # the loop's copies of the reconstructors (int16 by default: control/reconstructor.py)
        from .control.reconstructor import LoopMatrix

        rdt = str(f.reconstructor_dtype)
        self.L_r = LoopMatrix(self.R_r, rdt)
        self.L_b = LoopMatrix(self.R_b, rdt) if self.bwfs is not None else None
        self.L_boot = LoopMatrix(self.R_boot, rdt) if self.rwfs_boot is not None else None

        wl_sci = [float(v) for v in cfg.piaan.wavelengths_m]
        self.wavelengths_m = [self.rwfs_wavelength_m, self.bwfs_wavelength_m] + wl_sci
        self.science_slice = slice(2, 2 + len(wl_sci))
        self.ifu = PiaanIFU.from_config(cfg, pupil) if cfg.piaan.enabled else None

        # long-exposure PSF at 730 nm (or the science wavelength closest to it)
        import hcipy

        self.psf_index = 2 + int(np.argmin(np.abs(np.asarray(wl_sci) - 730e-9)))
        lam = self.wavelengths_m[self.psf_index]
        fg = hcipy.make_focal_grid(q=2, num_airy=8, spatial_resolution=lam / pupil.diameter_m)
        # hcipy's MFT takes the output grid in angular wavenumber: scale the angles by 2 pi / lambda
        self._mft = hcipy.MatrixFourierTransform(pupil.grid, fg.scaled(2 * np.pi / lam))
        self._psf_shape = fg.shape
        self.psf_axis_lod = np.asarray(fg.x).reshape(fg.shape)[0] / (lam / pupil.diameter_m)
        amp = np.asarray(pupil.transmission, dtype=np.complex128)
        self._psf_amp = amp
        self._psf_peak = float(np.max(np.abs(self._mft.forward(hcipy.Field(amp, pupil.grid))) ** 2))
        # the loop's separable form of the same transform, complex64 (psf_730_fast)
        n = pupil.n_px
        xp = np.asarray(pupil.grid.x).reshape(n, n)[0]                 # pupil x [m] (= y)
        th = np.asarray(fg.x).reshape(fg.shape)[0]                      # focal angle [rad]
        ang = np.exp(-2j * np.pi * np.outer(th, xp) / lam)              # (n_focal, n)
        self._psf_ax = np.ascontiguousarray(ang, dtype=np.complex64)
        self._psf_ax_t = np.ascontiguousarray(ang.T, dtype=np.complex64)
        self._psf_t32 = np.asarray(pupil.transmission, dtype=np.float32)
        e0 = self._psf_ax @ self._psf_t32.reshape(n, n).astype(np.complex64) @ self._psf_ax_t
        self._psf_peak_fast = float(np.max(np.abs(e0) ** 2))
        # the loop's float32/int16 copy of the modal projection (project_modes_fast)
        self._L_proj = LoopMatrix(self._modes_w, rdt)
        return self

    # ------------------------------------------------------------------ per-run helpers
    def new_dm_stack(self) -> DMStack:
        return DMStack(self)

    def project_modes(self, opd_m: np.ndarray) -> np.ndarray:
        """KL coefficients [m OPD RMS] of an OPD map (projection with the pupil weights)."""
        return self._modes_w @ opd_m.astype(np.float32)

    def project_modes_fast(self, opd_m: np.ndarray) -> np.ndarray:
        """:meth:`project_modes` through the loop's matrix storage (``fidelity.reconstructor_dtype``)."""
        return self._L_proj.matvec(opd_m)

    def low_order_rms_m(self, opd_m: np.ndarray) -> float:
        """RMS [m] of the part of ``opd_m`` within 3 cycles per pupil (piston removed)."""
        return float(self.low_order.rms(opd_m))

    def psf_730(self, phase_rad: np.ndarray) -> np.ndarray:
        """Instantaneous PSF at 730 nm, normalised to the unaberrated peak."""
        import hcipy

        e = hcipy.Field(self._psf_amp * np.exp(1j * phase_rad), self.pupil.grid)
        img = np.abs(np.asarray(self._mft.forward(e))) ** 2 / self._psf_peak
        return img.reshape(self._psf_shape)

    def psf_730_fast(self, phase_rad: np.ndarray) -> np.ndarray:
        """:meth:`psf_730` as two complex64 matrix products (the separable MFT; ~5x cheaper,
        same image to float32 rounding - ``tests/test_instrument.py``)."""
        from .wfs.base import pupil_field

        n = self.pupil.n_px
        e = np.empty((n, n), dtype=np.complex64)
        pupil_field(self._psf_t32, phase_rad, 1.0, e)          # phase [rad]: k = 1
        f = self._psf_ax @ e @ self._psf_ax_t
        return (f.real ** 2 + f.imag ** 2) / np.float32(self._psf_peak_fast)
