"""Long-exposure accumulators of a run: ``add(frame)`` every frame, ``result()`` at the end.

Each accumulator reads a :class:`Frame` (the residual OPD of every wavelength row, the
turbulent OPD, the HODM clipping count, whether the frame is in the averaging window) and
returns record variables (:mod:`ristretto_grid.record`) from ``result()``:

- :class:`ResidualStatistics`: residual WFE at the R-WFS wavelength row (variance averaged
  over the averaging window), the low-order part (within 3 cycles per pupil) and the
  open-loop WFE every ``1 ms``, Marechal Strehl per science wavelength (every
  ``science_every`` frames), residual variance per
  KL mode every 5 ms, HODM clipping, and the decimated time series;
- :class:`PsfAccumulator`: the long-exposure PSF at 730 nm every 2.5 ms;
- :class:`FocalPlaneAccumulator`: the long-exposure PSF and perfect-coronagraph PSF at every
  science wavelength, one wavelength in turn every ~5 ms, and the contrast curves;
- :class:`ResidualPsdAccumulator`: the spatial PSD of the residual OPD at the R-WFS wavelength
  and at 730 nm, on the focal-plane stride;
- :class:`TemporalPsdAccumulator`: temporal PSDs of the loop's modal measurements in mode
  bins, beside the integrator's |E(f)|^2;
- :class:`TelemetryRecorder`: the subsampled telemetry of ``record.telemetry`` (modal residual,
  DM commands, WFS measurements);
- :class:`CouplingAccumulator`: the PIAAN star and planet couplings per fiber and science
  wavelength every ``LoopSettings.coupling_every`` frames (``piaan.decimation`` or the science
  stride; the mean of the instantaneous couplings).

Averages run over the frames with ``frame.averaging`` (from ``t_converged_s`` on, see
control/sequence.py). The science outputs (Strehl, PSF, couplings) read the science rows
of the residual; an accumulator's ``wants_science(k, averaging)`` says whether frame ``k``
needs them, and the loop computes those rows only then (``fidelity.science_sample_s``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, List, Optional

import numpy as np

from ..optics.coronagraph import azimuthal_profile, radial_bins
from ..optics.spatial_psd import SpatialPsd, azimuthal_average
from ..record import N_FIBERS, TEMPORAL_MODE_BINS
from ..servo import rejection2


@dataclass
class Frame:
    """What the accumulators see of frame ``k``."""

    k: int
    t_s: float
    residual_m: np.ndarray         # (n_rows, N) float32 residual OPD [m] per wavelength row
    turbulence_m: np.ndarray       # (n_rows, N) float32 turbulent OPD [m] (before correction)
    residual_var_m2: float         # pupil variance of the residual at the R-WFS row [m^2]
    n_clipped: int                 # HODM actuators clipped at the stroke in this frame
    averaging: bool
    science: bool = True           # the science rows (rows.science) are this frame's; False: stale


class ResidualStatistics:
    """WFE, low-order WFE, open-loop WFE, Strehl, per-mode variance, clipping, time series."""

    def __init__(self, inst: Any, rate_hz: float, n_frames: int, science_every: int = 1):
        self.inst = inst
        self.science_every = max(1, int(science_every))   # Strehl every ... frames
        rows = inst.rows
        self.row = rows.rwfs
        self.sci = rows.science
        self.k_sci2 = ((2 * np.pi / np.asarray(rows.wavelengths_m)) ** 2)[self.sci]
        self.w64 = inst.pupil_weights
        self.w = self.w64.astype(np.float32)
        self.n_frames = n_frames
        self.ts_every = max(1, int(round(rate_hz * 1e-3)))     # 1 ms time series
        self.proj_every = max(1, int(round(rate_hz * 5e-3)))   # modal projection every 5 ms
        self.n_avg = 0
        self.var_acc = 0.0
        self.strehl_acc = np.zeros(rows.n_science)
        self.n_strehl = 0
        self.lo_acc, self.n_lo = 0.0, 0
        self.ol_acc, self.n_ol = 0.0, 0
        self.mode_acc = np.zeros(inst.n_modes)
        self.n_mode = 0
        self.clipped_acc = 0
        self.ts_t: List[float] = []
        self.ts_wfe: List[float] = []
        self.ts_lo: List[float] = []

    def add(self, f: Frame) -> None:
        self.clipped_acc += f.n_clipped
        r0 = f.residual_m[self.row]
        if f.k % self.ts_every == 0:
            self.ts_t.append(f.t_s)
            self.ts_wfe.append(math.sqrt(max(f.residual_var_m2, 0.0)) * 1e9)
            lo = self.inst.low_order_rms_m(r0)
            self.ts_lo.append(lo * 1e9)
            am = f.turbulence_m[self.row]
            mo = float(self.w @ am)
            self.ol_acc += float(self.w @ (am * am)) - mo * mo
            self.n_ol += 1
            if f.averaging:
                self.lo_acc += lo * lo
                self.n_lo += 1
        if f.averaging:
            self.n_avg += 1
            self.var_acc += f.residual_var_m2
            if self.wants_science(f.k, True):
                if not f.science:
                    raise ValueError(f"frame {f.k}: the Strehl needs its science rows")
                rs = f.residual_m[self.sci]
                means = (rs @ self.w).astype(np.float64)
                var_sci = np.einsum("ij,ij,j->i", rs, rs, self.w).astype(np.float64) - means * means
                self.strehl_acc += np.exp(-var_sci * self.k_sci2)
                self.n_strehl += 1
            if f.k % self.proj_every == 0:
                b = self.inst.projection.coefficients_fast(r0)
                self.mode_acc += b * b
                self.n_mode += 1

    def wants_science(self, k: int, averaging: bool) -> bool:
        return averaging and k % self.science_every == 0

    def result(self) -> Dict[str, Any]:
        out: Dict[str, Any] = {
            "wfe_nm": math.sqrt(self.var_acc / max(self.n_avg, 1)) * 1e9,
            "wfe_low_order_nm": math.sqrt(self.lo_acc / max(self.n_lo, 1)) * 1e9 if self.n_lo else float("nan"),
            "wfe_open_loop_nm": math.sqrt(self.ol_acc / max(self.n_ol, 1)) * 1e9,
            "strehl": self.strehl_acc / max(self.n_strehl, 1),
            "hodm_clipped": self.clipped_acc / self.n_frames,
            "_time": np.asarray(self.ts_t),
            "wfe_nm_t": np.asarray(self.ts_wfe),
            "wfe_low_order_nm_t": np.asarray(self.ts_lo),
        }
        if self.n_mode:
            out["mode_residual_var"] = self.mode_acc / self.n_mode * 1e18
        return out


class PsfAccumulator:
    """Long-exposure PSF at 730 nm (``inst.psf``), one instantaneous PSF every 2.5 ms."""

    def __init__(self, inst: Any, rate_hz: float):
        self.psf = inst.psf
        self.row = inst.rows.psf
        self.k_phase = (2 * np.pi / np.asarray(inst.rows.wavelengths_m))[self.row]   # float64 [rad/m]
        self.every = max(1, int(round(rate_hz * 2.5e-3)))
        self.acc = None
        self.n = 0

    def wants_science(self, k: int, averaging: bool) -> bool:
        return averaging and k % self.every == 0

    def add(self, f: Frame) -> None:
        if f.averaging and f.k % self.every == 0:
            if not f.science:
                raise ValueError(f"frame {f.k}: the PSF needs its science rows")
            p = self.psf.image_fast(f.residual_m[self.row] * self.k_phase)
            self.acc = p.astype(np.float64) if self.acc is None else self.acc + p
            self.n += 1

    def result(self) -> Dict[str, Any]:
        return {"psf_730": self.acc / self.n} if self.n else {}


class CouplingAccumulator:
    """PIAAN couplings (``inst.ifu.couple``) of the residual phase at the science rows."""

    def __init__(self, inst: Any, decimation: int):
        self.ifu = inst.ifu
        rows = inst.rows
        self.sci = rows.science
        self.k_sci32 = (2 * np.pi / np.asarray(rows.wavelengths_m))[self.sci, None].astype(np.float32)
        self.every = max(1, int(decimation))
        self.phase = np.empty((rows.n_science, inst.pupil.n_px ** 2), dtype=np.float32)
        self.star = np.zeros((N_FIBERS, rows.n_science))
        self.planet = np.zeros((N_FIBERS, rows.n_science))
        self.n = 0

    def wants_science(self, k: int, averaging: bool) -> bool:
        return averaging and k % self.every == 0

    def add(self, f: Frame) -> None:
        if f.averaging and f.k % self.every == 0:
            if not f.science:
                raise ValueError(f"frame {f.k}: the couplings need their science rows")
            np.multiply(f.residual_m[self.sci], self.k_sci32, out=self.phase)
            s_, p_ = self.ifu.couple(self.phase)
            self.star += s_
            self.planet += p_
            self.n += 1

    def result(self) -> Dict[str, Any]:
        if not self.n:
            return {}
        planet = self.planet / self.n
        planet[0] = np.nan                # no planet in the central fiber
        return {"rho_star": self.star / self.n, "rho_planet": planet}


class FocalPlaneAccumulator:
    """Long-exposure PSF and perfect-coronagraph PSF at every science wavelength
    (``inst.focal``, optics/coronagraph.py) and their contrast curves.

    One wavelength per sample, in turn, every ``every`` frames (a stride coprime with the LODM
    offload period, so that each wavelength still visits every phase of the offload cycle):
    one transform per sample keeps the cost a few per cent of a frame.
    """

    SEPARATION_STEP_LOD0 = 0.5       # width of the contrast curves' annuli [lambda0/D]
    FIBER_SEPARATION_LOD0 = 2.0      # the outer fibers' separation [lambda0/D]

    def __init__(self, inst: Any, every: int):
        self.focal = inst.focal
        rows = inst.rows
        self.sci = rows.science
        self.k_phase = (2 * np.pi / np.asarray(rows.wavelengths_m))[self.sci]   # float64 [rad/m]
        self.every = max(1, int(every))
        nw = rows.n_science
        self.acc_psf = np.zeros((nw,) + self.focal.shape)
        self.acc_coro = np.zeros((nw,) + self.focal.shape)
        self.n = np.zeros(nw, dtype=np.int64)
        self.n_samples = 0

    def wants_science(self, k: int, averaging: bool) -> bool:
        return averaging and k % self.every == 0

    def add(self, f: Frame) -> None:
        if f.averaging and f.k % self.every == 0:
            if not f.science:
                raise ValueError(f"frame {f.k}: the focal-plane images need their science rows")
            i = self.n_samples % len(self.n)
            self.n_samples += 1
            psf, coro = self.focal.images_fast(i, f.residual_m[self.sci.start + i] * self.k_phase[i])
            self.acc_psf[i] += psf
            self.acc_coro[i] += coro
            self.n[i] += 1

    def result(self) -> Dict[str, Any]:
        if not np.all(self.n):
            return {}
        psf = (self.acc_psf / self.n[:, None, None]).astype(np.float32)
        coro = (self.acc_coro / self.n[:, None, None]).astype(np.float32)
        fp = self.focal
        max_lod0 = float(fp.axis_lod0[-1]) - self.SEPARATION_STEP_LOD0 / 2
        centres, idx = radial_bins(fp.separation_lod0(), self.SEPARATION_STEP_LOD0, max_lod0)
        prof = np.array([azimuthal_profile(c, idx, len(centres)) for c in coro])   # (nw, 3, n_sep)
        j2 = int(np.argmin(np.abs(centres - self.FIBER_SEPARATION_LOD0)))
        return {"psf": psf, "psf_coronagraph": coro,
                "contrast_mean": prof[:, 0], "contrast_std": prof[:, 1], "contrast_max": prof[:, 2],
                "contrast_2lod": float(np.mean(prof[:, 0, j2])),
                "_separation_lod0": centres}


class ResidualPsdAccumulator:
    """Long-exposure spatial PSD of the residual OPD (optics/spatial_psd.py) at the R-WFS
    wavelength row and at the science row closest to 730 nm, every ``every`` frames."""

    STEP_CYCLES = 0.5            # annuli of the azimuthal average [cycles per pupil]
    HALF_WIDTH_2D_CYCLES = 32.0  # the stored 2-D PSD: |kx|, |ky| <= this [cycles per pupil]

    def __init__(self, inst: Any, every: int):
        rows = inst.rows
        self.rows = (rows.rwfs, rows.psf)
        self.wavelengths_m = tuple(rows.wavelengths_m[r] for r in self.rows)
        self.every = max(1, int(every))
        self.est = [SpatialPsd(inst.pupil) for _ in self.rows]

    def wants_science(self, k: int, averaging: bool) -> bool:
        return averaging and k % self.every == 0

    def add(self, f: Frame) -> None:
        if f.averaging and f.k % self.every == 0:
            if not f.science:
                raise ValueError(f"frame {f.k}: the residual PSD needs its science rows")
            for r, e in zip(self.rows, self.est):
                e.add(f.residual_m[r])

    def result(self) -> Dict[str, Any]:
        if not self.est[0].count:
            return {}
        e0 = self.est[0]
        kc = e0.k_cycles_per_pupil()
        maps = [e.mean_psd for e in self.est]
        k, _ = azimuthal_average(maps[0], kc, self.STEP_CYCLES)
        prof = np.array([azimuthal_average(m, kc, self.STEP_CYCLES)[1] for m in maps])
        k1 = (np.arange(e0.n) - e0.n // 2) * e0.dk * e0.diameter_m
        keep = np.abs(k1) <= self.HALF_WIDTH_2D_CYCLES + 1e-9
        return {"residual_psd": prof,
                "residual_psd_2d": np.array([m[np.ix_(keep, keep)] for m in maps], dtype=np.float32),
                "_psd_k_cycles": k, "_psd_k2d_cycles": k1[keep], "_psd_wavelength_m": np.array(self.wavelengths_m)}


class TemporalPsdAccumulator:
    """Temporal PSDs of the loop's own modal measurements (the sensors' estimate of the
    residual, every frame of the averaging window) in mode bins, beside the integrator's
    closed-loop rejection |E(f)|^2 of each bin (:meth:`rejection2`).

    Welch estimate: segments of ``segment`` frames, Hann window, one-sided, averaged over the
    bin's modes: PSD [m^2 / Hz] of a mode's coefficient (unit-RMS modes: m of OPD RMS).

    The bins are KL ranges clipped to the ``n_modes - n_petal`` KL modes, then, with ``n_petal``
    petal modes (appended after the KL modes), one bin of them (label ``petal``)."""

    BINS = TEMPORAL_MODE_BINS

    def __init__(self, n_modes: int, rate_hz: float, segment: int = 128, n_petal: int = 0):
        self.rate_hz = float(rate_hz)
        self.segment = int(segment)
        n_kl = n_modes - int(n_petal)
        self.bins = [(lo - 1, min(hi, n_kl)) for lo, hi in self.BINS if lo <= n_kl]
        self.labels = [f"{lo + 1}-{hi}" for lo, hi in self.bins]
        if n_petal:
            self.bins.append((n_kl, n_modes))
            self.labels.append("petal")
        self.buf = np.zeros((self.segment, n_modes))
        self.fill = 0
        win = np.hanning(self.segment)
        self.win = win[:, None]
        self.scale = 2.0 / (self.rate_hz * float(np.sum(win ** 2)))    # one-sided density
        self.acc = np.zeros((len(self.bins), self.segment // 2 + 1))
        self.n_segments = 0

    def add(self, f: Frame, measurement: np.ndarray) -> None:
        """Take frame ``f``'s modal measurement (n_modes,) [m]; frames outside the averaging
        window (and the modulated bootstrap's) restart the segment."""
        if not f.averaging:
            self.fill = 0
            return
        self.buf[self.fill] = measurement
        self.fill += 1
        if self.fill == self.segment:
            x = self.buf - self.buf.mean(axis=0)
            p = np.abs(np.fft.rfft(x * self.win, axis=0)) ** 2 * self.scale     # (n_f, n_modes)
            p[0] *= 0.5
            if self.segment % 2 == 0:
                p[-1] *= 0.5
            for j, (lo, hi) in enumerate(self.bins):
                self.acc[j] += p[:, lo:hi].mean(axis=1)
            self.n_segments += 1
            self.fill = 0

    def frequencies_hz(self) -> np.ndarray:
        return np.fft.rfftfreq(self.segment, 1.0 / self.rate_hz)

    def rejection2(self, gains: np.ndarray, delay_frames: int, leak: float) -> np.ndarray:
        """(n_bins, n_f) mean over each bin's modes of the integrator's |E(f)|^2 with the modes'
        ``gains`` (their final loop gains, NaN-free)."""
        f = self.frequencies_hz() / self.rate_hz
        return np.array([np.mean(rejection2(f[None, :], np.asarray(gains[lo:hi])[:, None], delay_frames, leak), axis=0)
                         for lo, hi in self.bins])

    def result(self) -> Dict[str, Any]:
        if not self.n_segments:
            return {}
        return {"temporal_psd": self.acc / self.n_segments, "_temporal_freq_hz": self.frequencies_hz(),
                "_mode_bins": np.array(self.labels)}


class TelemetryRecorder:
    """Subsampled loop telemetry (``record.telemetry``): every ``every`` frames of the whole run
    (frames 0, every, 2 every, ...), in the basis modes ``modes`` (0-based; KL then petal):

    - ``telemetry_residual``: the modal residual, the pupil-weighted projection of the residual
      OPD at the R-WFS wavelength row on the modes (:class:`~ristretto_grid.instrument.ModalProjection`,
      float32) [m OPD RMS];
    - ``telemetry_hodm``: the HODM modal command acting during the frame (the law's output
      ``delay_frames`` earlier, this frame's with ``ablation.lag_free``; before the stroke
      clipping) [m OPD RMS];
    - ``telemetry_lodm``: the LODM's shape in the modes during the frame (runs with an LODM) [m];
    - ``telemetry_rwfs``, ``telemetry_bwfs``: the frame's modal measurements of the R-WFS (the
      modulated bootstrap sensor during an acquisition) and of the B-WFS (runs with one), NaN in
      the modes a sensor did not measure in that frame [m OPD RMS].

    The pseudo-open-loop turbulence of a mode is ``residual + hodm + lodm``. The buffers are
    allocated for the whole run at the start (config.telemetry_layout bounds them)."""

    def __init__(self, inst: Any, modes: Any, every: int, n_frames: int, frame_s: float):
        self.every = max(1, int(every))
        self.modes = np.asarray(modes, dtype=np.intp)
        self._full = np.empty(inst.n_modes, dtype=np.float32)    # one measurement on every basis mode
        self.frame_s = float(frame_s)
        n = (int(n_frames) - 1) // self.every + 1
        nm = len(self.modes)
        self.weighted = np.ascontiguousarray(inst.projection.weighted[self.modes])   # (n_sel, N) float32
        self.lodm = inst.lodm
        self.lodm_matrix = None
        if inst.lodm is not None:
            # LODM OPD (2 x its surface) per unit actuator position, projected on the modes
            self.lodm_matrix = np.ascontiguousarray((2.0 * (inst.lodm.influence.T @ self.weighted.T.astype(np.float64))).T)
        self.row = inst.rows.rwfs
        self.t_s = np.zeros(n)
        self.residual = np.full((n, nm), np.nan, dtype=np.float32)
        self.hodm = np.full((n, nm), np.nan, dtype=np.float32)
        self.lodm_shape = np.full((n, nm), np.nan, dtype=np.float32) if inst.lodm is not None else None
        self.rwfs = np.full((n, nm), np.nan, dtype=np.float32)
        self.bwfs = np.full((n, nm), np.nan, dtype=np.float32) if inst.bwfs is not None else None
        self.n = 0

    def wants(self, k: int) -> bool:
        return k % self.every == 0

    def take_command(self, k: int, applied_m: np.ndarray) -> None:
        """The HODM modal command acting during frame ``k`` (call before the law's step)."""
        if self.wants(k):
            self.hodm[k // self.every] = applied_m[self.modes]

    def add(self, f: Frame, rwfs_m: Optional[np.ndarray], rwfs_modes: Any,
            bwfs_m: Optional[np.ndarray], bwfs_modes: Any) -> None:
        """Frame ``f``'s residual and LODM shape, and the sensors' measurements: ``rwfs_m`` of
        the basis modes ``rwfs_modes`` (an index array or slice into the measurement vector's
        modes), ``bwfs_m`` (None: the B-WFS did not measure) of ``bwfs_modes``."""
        if not self.wants(f.k):
            return
        j = f.k // self.every
        self.t_s[j] = f.t_s
        self.residual[j] = self.weighted @ f.residual_m[self.row]
        if self.lodm_shape is not None:
            self.lodm_shape[j] = self.lodm_matrix @ self.lodm.position_m
        if rwfs_m is not None:
            self.rwfs[j] = self._on_modes(rwfs_m, rwfs_modes)
        if bwfs_m is not None and self.bwfs is not None:
            self.bwfs[j] = self._on_modes(bwfs_m, bwfs_modes)
        self.n = j + 1

    def _on_modes(self, values: np.ndarray, modes: Any) -> np.ndarray:
        """``values`` (one per basis mode of ``modes``) on the recorded modes, NaN elsewhere."""
        self._full.fill(np.nan)
        self._full[modes] = values
        return self._full[self.modes]

    def result(self) -> Dict[str, Any]:
        n = self.n
        out: Dict[str, Any] = {"telemetry_residual": self.residual[:n], "telemetry_hodm": self.hodm[:n],
                               "telemetry_rwfs": self.rwfs[:n], "_telemetry_time_s": self.t_s[:n].copy(),
                               "_telemetry_mode": self.modes + 1}
        if self.lodm_shape is not None:
            out["telemetry_lodm"] = self.lodm_shape[:n]
        if self.bwfs is not None:
            out["telemetry_bwfs"] = self.bwfs[:n]
        return out
