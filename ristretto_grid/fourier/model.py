"""The Fourier (PSD) model of one run: residual PSD term by term -> WFE, Strehl, PSF, coupling.

What it models (SPEC section 8; the terms are documented in :mod:`ristretto_grid.fourier.terms`)
------------------------------------------------------------------------------------------
The steady state of the loop after the WFS hand-over: the B-WFS (Zernike, 925 nm) controls
the spatial frequencies of KL modes ``first_mode..last_mode`` of ``xao.bwfs`` (the annulus
``sqrt((first-1)/(pi A)) <= |k| < sqrt(last/(pi A))``, ``A`` the pupil area, KL modes being
ordered by spatial frequency: 1-100 -> ``|k| D < 6.43``; :func:`terms.mode_radius`) with gain
``xao.bwfs.gain``; the R-WFS (pyramid,
1600 nm) the rest of the controlled domain with ``xao.gain`` (both at ``xao.rate_hz`` with
``xao.delay_frames``). ``xao.bwfs.enabled=false``: the R-WFS controls everything.
The controlled domain is the HODM square ``|kx|,|ky| < (n_act - 1) / (2 D)`` within the disc
of ``fidelity.n_modes`` modes and the WFS Nyquist band (``fidelity`` gives the sampling, so a
``quick`` Fourier run models the ``quick`` end-to-end instrument).

Per science wavelength the residual OPD PSD is
``fitting + aliasing + servo_lag + noise + dar + chromatism + servo_dar`` on the grid of
:class:`~ristretto_grid.fourier.psd.FrequencyGrid` (``n = 2 pupil_px``, ``dk = 1/(2D)``);
the von Karman power beyond the grid is added to the fitting term (analytic tail). From it:

* WFE per term [nm RMS] and in total, at every science wavelength (``dar`` and
  ``chromatism`` depend on it; the record's ``wfe_nm`` is at ``piaan.lambda0_m``);
* Strehl ``exp(-sigma^2)`` (Marechal, as the e2e record) per wavelength;
* the structure function ``D(r)`` and coherence ``Gamma = exp(-D/2)``, hence the long-exposure
  PSF (``psf_730``) and the couplings through the PIAAN (:mod:`ristretto_grid.fourier.coupling`).

Not modelled: optical gains of the pyramid (perfectly compensated, linear sensors), LODM
offload, DM dynamics and stroke, low-wind effect, vibrations, non-common-path errors,
reconstruction error of the modal basis (the least-squares reconstructor is perfect in its
band), and the "modal aliasing" of the frequencies between the controlled domain and the WFS
Nyquist frequency.

Public API
----------
``FourierModel(config)``            the model of one run config (RunConfig, DictConfig or plain dict)
``FourierModel.evaluate()``         -> :class:`FourierResult`
``simulate_fourier(config)``        -> record Dataset (the sweep's ``model=fourier`` run function)
``prepare_instrument(config)``      builds the PIAAN coupling once (the sweep's prepare hook)
"""
from __future__ import annotations

import dataclasses
import json
import os
import socket
import time
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np
import xarray as xr

from .. import record
from ..cache import cached_arrays
from ..config import (ConfigError, ConfigLike, PiaanConfig, RunConfig, WFSConfig, as_structured, resolve,
                      to_plain, validate)
from ..optics.pupil import VLT_DIAMETER_M, VLT_OBSTRUCTION_M, make_pupil
from ..optics.spatial_psd import azimuthal_average
from ..piaan import PiaanIFU
from ..servo import Integrator
from . import control as fcontrol
from . import inputs, psd, terms
from .coupling import CoherenceCoupling, from_piaan

#: Order of the error terms in outputs.
#: ``dar`` is the DAR error of a perfect temporal response, ``servo_dar`` the lag x DAR cross-term
#: (signed: its WFE is ``sign(v) sqrt(|v|)``, negative where it lowers the variance).
#: Appended last so that the indices of the older terms are unchanged.
TERMS = ("fitting", "aliasing", "servo_lag", "noise", "dar", "chromatism", "servo_dar")
#: Terms whose variance may be negative (reported signed).
SIGNED_TERMS = ("servo_dar",)

#: Long-exposure PSF stored in the record: half-width [lambda/D at 730 nm] (sampling 0.5 lambda/D).
PSF_HALF_WIDTH_LOD = 24.0
PSF_WAVELENGTH_M = 730e-9
LOW_ORDER_CYCLES = 3.0       # wfe_low_order_nm: |k| D < 3


@dataclass
class FourierResult:
    """Everything the Fourier model computes for one run."""

    wavelengths_m: np.ndarray
    terms_psd: Dict[str, np.ndarray]            # name -> (n_wl, n, n) OPD PSD [m^2 m^2]
    tail_variance_m2: float                     # von Karman OPD variance beyond the grid [m^2]
    wfe_terms_nm: Dict[str, np.ndarray]         # name -> (n_wl,) [nm RMS]
    wfe_nm: np.ndarray                          # (n_wl,) total [nm RMS]
    wfe_low_order_nm: np.ndarray                # (n_wl,)
    wfe_open_loop_nm: float
    strehl: np.ndarray                          # (n_wl,) Marechal
    gamma: np.ndarray                           # (n_wl, 2n, 2n) long-exposure coherence
    rho_star: np.ndarray                        # (7, n_wl)
    rho_planet: np.ndarray                      # (7, n_wl), fiber 0 NaN
    psf_730: Optional[np.ndarray]
    psf_axis_lod: Optional[np.ndarray]
    info: Dict[str, Any] = field(default_factory=dict)


class FourierModel:
    """Fourier (PSD) model of one run config (see the module docstring).

    Parameters
    ----------
    config : RunConfig, DictConfig or plain dict
        The run config (validated unless ``_validated``); kept as a :class:`RunConfig` in ``c``.
    coupling : CoherenceCoupling, optional
        Instrument coupling to use instead of the PIAAN built from ``config`` (tests).
    n_alias : int
        Aliasing shifts ``|m|, |n| <= n_alias`` of the WFS sampling frequency (2: the terms
        beyond change the aliasing WFE by < 0.3 %).
    """

    def __init__(self, config: Any, *, coupling: Optional[CoherenceCoupling] = None, n_alias: int = 2,
                 _validated: bool = False):
        c = as_structured(config)
        if not _validated:
            validate(c)
        self.c: RunConfig = c
        self.diameter_m = VLT_DIAMETER_M
        self.n_px = int(c.fidelity.pupil_px)
        self.grid = psd.FrequencyGrid.for_pupil(self.diameter_m, self.n_px)
        self.wavelengths_m = np.asarray(c.piaan.wavelengths_m, dtype=float)
        self.n_alias = int(n_alias)
        self.layers = inputs.layers_from_config(c)
        self.turbulence = bool(c.atmosphere.enabled)
        x = c.xao
        self.ctrl_r = Integrator(float(x.rate_hz), int(x.delay_frames), float(x.gain), float(x.leak))
        self.bwfs_on = bool(x.bwfs.enabled)
        self.ctrl_b = Integrator(float(x.rate_hz), int(x.delay_frames), float(x.bwfs.gain), float(x.leak))
        self._coupling = coupling
        self.pupil_area_m2 = 0.25 * np.pi * (VLT_DIAMETER_M ** 2 - VLT_OBSTRUCTION_M ** 2)
        self.wfs_r = self._wfs_model(x.rwfs)
        self.wfs_b = self._wfs_model(x.bwfs) if self.bwfs_on else None

    # ------------------------------------------------------------------ construction helpers
    def _wfs_model(self, w: WFSConfig) -> terms.WfsModel:
        det = w.detector
        rate = float(self.c.xao.rate_hz)
        n_ph = float(det.flux_photons_per_ms) * 1e3 * float(det.duty_cycle) / rate
        kind = str(w.type)
        zs2 = 0.0
        if kind == "zernike":
            zs2 = _zernike_s2(self.n_px, float(w.phase_shift_rad), float(w.dot_diameter_lod))
        return terms.WfsModel(kind=kind, wavelength_m=float(w.wavelength_m),
                              n_subap=int(self.c.fidelity.n_subap), diameter_m=self.diameter_m,
                              pupil_area_m2=self.pupil_area_m2, photons_per_frame=n_ph,
                              excess_noise_factor=float(det.excess_noise_factor),
                              read_noise_e=float(det.read_noise_e),
                              sides=int(w.sides), modulation_lod=float(w.modulation_lod),
                              zernike_sensitivity2=zs2, dot_diameter_lod=float(w.dot_diameter_lod))

    @property
    def coupling(self) -> Optional[CoherenceCoupling]:
        if self._coupling is None and self.c.piaan.enabled:
            self._coupling = instrument_coupling(self.c)
        return self._coupling

    def domains(self) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(controlled, bwfs, rwfs)`` boolean masks on the grid."""
        f = self.c.fidelity
        controlled = terms.controlled_domain(self.grid, self.diameter_m, int(f.hodm_actuators),
                                             int(f.n_modes), [int(f.n_subap)], self.pupil_area_m2)
        bd = np.zeros_like(controlled)
        if self.bwfs_on:
            b = self.c.xao.bwfs
            k_lo = terms.mode_radius(int(b.first_mode) - 1, self.diameter_m, self.pupil_area_m2)
            k_hi = terms.mode_radius(int(b.last_mode), self.diameter_m, self.pupil_area_m2)
            bd = controlled & (self.grid.k >= k_lo) & (self.grid.k < k_hi)
        return controlled, bd, controlled & ~bd

    def open_loop_psd(self) -> np.ndarray:
        """Piston-removed von Karman OPD PSD on the grid (zero without turbulence)."""
        if not self.turbulence:
            return np.zeros(self.grid.k.shape)
        w = psd.von_karman_opd(self.grid.k, self.layers.r0_500_m, self.layers.outer_scale_m)
        return w * psd.piston_filter(self.grid.k, self.diameter_m)

    def _w_of_k(self, kx, ky):
        if not self.turbulence:
            return np.zeros(np.shape(kx))
        return psd.von_karman_opd(np.hypot(kx, ky), self.layers.r0_500_m, self.layers.outer_scale_m)

    # ------------------------------------------------------------------ evaluation
    def stable(self) -> Tuple[bool, str]:
        if fcontrol.is_adaptive(self.c.xao):      # bounded optimized gains / delay-free bound: stable
            return True, ""
        bad = []
        for name, ctl, on in (("xao", self.ctrl_r, True), ("xao.bwfs", self.ctrl_b, self.bwfs_on)):
            if on and not ctl.is_stable:
                bad.append(f"{name}: integrator gain {ctl.gain} with a {ctl.delay_frames}-frame delay is unstable")
        return (not bad), "; ".join(bad)

    def psd_terms(self) -> Dict[str, np.ndarray]:
        """Term name -> OPD PSD, shape (n_wl, n, n) (achromatic terms broadcast)."""
        c = self.c
        g = self.grid
        lay = self.layers
        nw = self.wavelengths_m.size
        w_open = self.open_loop_psd()
        pf = psd.piston_filter(g.k, self.diameter_m)
        controlled, bd, rd = self.domains()
        atm = c.atmosphere
        noise_on = bool(c.noise.enabled)
        noise_of = {id(self.wfs_r): noise_on and bool(c.noise.rwfs),
                    id(self.wfs_b): noise_on and bool(c.noise.bwfs)}
        chromatic = bool(atm.index_chromatism)
        groups = [(rd, self.wfs_r, self.ctrl_r)]
        if self.bwfs_on and np.any(bd):
            groups.append((bd, self.wfs_b, self.ctrl_b))
        groups, noise_factor = fcontrol.fuse_groups(self, groups, noise_of)   # weighted fusion
        groups = fcontrol.expand_groups(self, groups, w_open)   # optimized gains / predictor / IIR
        shape = (nw,) + g.k.shape
        out = {name: np.zeros(shape) for name in TERMS}
        out["fitting"][:] = terms.fitting_psd(w_open, controlled)
        if chromatic and self.turbulence:
            # the uncorrected turbulence is seen with the air index of each science wavelength:
            # (n(lambda) - 1) / (n(lambda_rwfs) - 1) times the OPD the R-WFS row sees (the e2e's
            # atmosphere.index_chromatism scales every row's OPD so, the uncontrolled part included)
            n_r = inputs.refractivity(self.wfs_r.wavelength_m, atm)
            for i, lam in enumerate(self.wavelengths_m):
                out["fitting"][i] *= (inputs.refractivity(lam, atm) / n_r) ** 2
        for dom, wfs, ctl in groups:
            if self.turbulence:
                out["aliasing"][:] += terms.aliasing_psd(g, dom, wfs, ctl, lay.weights, lay.vx_mps, lay.vy_mps,
                                                         self._w_of_k, self.n_alias)
                servo = terms.servo_psd(g, w_open, dom, ctl, lay.weights, lay.vx_mps, lay.vy_mps)
                out["servo_lag"][:] += servo
                n_wfs = inputs.refractivity(wfs.wavelength_m, atm)
                for i, lam in enumerate(self.wavelengths_m):
                    shifts = inputs.dar_shifts_m(lay, wfs.wavelength_m, lam, atm)
                    if np.any(shifts):
                        both = terms.servo_dar_psd(g, w_open, dom, ctl, lay.weights, lay.vx_mps, lay.vy_mps, shifts)
                        dar = terms.dar_psd(g, w_open, dom, lay.weights, shifts)
                        out["dar"][i] += dar
                        out["servo_dar"][i] += both - servo - dar
                    if chromatic:
                        out["chromatism"][i] += terms.chromatism_psd(w_open, dom, n_wfs, inputs.refractivity(lam, atm))
            if noise_of.get(id(wfs), noise_on):
                out["noise"][:] += terms.noise_psd(g, dom, wfs, ctl, piston=pf)
        if self.c.xao.fusion == "weighted":
            out["noise"] *= noise_factor
        return out

    def evaluate(self) -> FourierResult:
        """Compute the PSD terms and everything derived from them."""
        t0 = time.perf_counter()
        g = self.grid
        lam = self.wavelengths_m
        nw = lam.size
        tps = self.psd_terms()
        tail = psd.tail_variance_opd(g.k_max, self.layers.r0_500_m, self.layers.outer_scale_m) \
            if self.turbulence else 0.0
        var = {name: tps[name].sum(axis=(1, 2)) * g.dk ** 2 for name in TERMS}
        var["fitting"] = var["fitting"] + tail
        total = sum(tps[name] for name in TERMS)                       # (nw, n, n)
        var_tot = total.sum(axis=(1, 2)) * g.dk ** 2 + tail
        lo = g.k * self.diameter_m < LOW_ORDER_CYCLES
        var_lo = total[:, lo].sum(axis=1) * g.dk ** 2
        w_open = self.open_loop_psd()
        var_ol = g.variance(w_open) + tail
        k2 = (2 * np.pi / lam) ** 2
        strehl = np.exp(-var_tot * k2)
        gam = np.empty(total.shape)
        for i in range(nw):
            d = psd.structure_function(total[i], g, lam[i])
            gam[i] = np.exp(-0.5 * d - tail * k2[i])
        rho_s = np.full((record.N_FIBERS, nw), np.nan)
        rho_p = np.full((record.N_FIBERS, nw), np.nan)
        psf = axis = None
        cpl = self.coupling
        if cpl is not None:
            if not np.allclose(cpl.wavelengths_m, lam):
                raise ValueError("coupling wavelengths differ from piaan.wavelengths_m")
            rho_s, rho_p = cpl.couple(gam)
            i730 = np.flatnonzero(np.isclose(lam, PSF_WAVELENGTH_M))
            if i730.size:
                g730 = gam[i730[0]]
            else:
                d = psd.structure_function(total.mean(axis=0), g, PSF_WAVELENGTH_M)
                g730 = np.exp(-0.5 * d - tail * (2 * np.pi / PSF_WAVELENGTH_M) ** 2)
            full = cpl.psf(g730)
            half = min(int(round(2 * PSF_HALF_WIDTH_LOD)), g.n // 2)
            cc = g.n // 2
            psf = full[cc - half:cc + half, cc - half:cc + half]
            axis = (np.arange(2 * half) - half) * 0.5
        to_nm = lambda v: 1e9 * np.sqrt(np.maximum(v, 0.0))  # noqa: E731
        signed_nm = lambda v: 1e9 * np.sign(v) * np.sqrt(np.abs(v))  # noqa: E731
        ilam0 = int(np.argmin(np.abs(lam - float(self.c.piaan.lambda0_m))))
        info = {
            "r0_500_m": self.layers.r0_500_m, "v_eff_mps": self.layers.v_eff_mps,
            "tau0_s": 0.314 * self.layers.r0_500_m / max(self.layers.v_eff_mps, 1e-12),
            "noise_gain_rwfs": self.ctrl_r.noise_gain,
            "noise_gain_bwfs": self.ctrl_b.noise_gain if self.bwfs_on else float("nan"),
            "photons_per_subap_rwfs": self.wfs_r.photons_per_subap,
            "photons_per_subap_bwfs": self.wfs_b.photons_per_subap if self.bwfs_on else float("nan"),
            "sensitivity2_bwfs": self.wfs_b.zernike_sensitivity2 if self.bwfs_on and self.wfs_b.kind == "zernike" else float("nan"),
            "grid_n": g.n, "grid_dk": g.dk, "lambda0_index": ilam0,
            "coupling_model": cpl.description if cpl is not None else "none (piaan.enabled=false)",
            "eval_s": time.perf_counter() - t0,
        }
        if fcontrol.is_adaptive(self.c.xao):
            info.update(fcontrol.control_info(self))
        return FourierResult(
            wavelengths_m=lam, terms_psd=tps, tail_variance_m2=float(tail),
            wfe_terms_nm={k: (signed_nm(v) if k in SIGNED_TERMS else to_nm(v)) for k, v in var.items()},
            wfe_nm=to_nm(var_tot),
            wfe_low_order_nm=to_nm(var_lo), wfe_open_loop_nm=float(to_nm(var_ol)),
            strehl=strehl, gamma=gam, rho_star=rho_s, rho_planet=rho_p, psf_730=psf,
            psf_axis_lod=axis, info=info)


# ---------------------------------------------------------------------- per-term PSD profiles
#: Names along the record's ``psd_term``: the model's terms and their sum.
PSD_TERMS = record.PSD_TERMS
assert PSD_TERMS == TERMS + ("total",), "record.PSD_TERMS must list fourier.model.TERMS, then total"


def term_psd_profiles(config: ConfigLike, wavelengths_m: Any, step_cycles: float = 0.5) -> Tuple[np.ndarray, np.ndarray]:
    """(k [cycles per pupil], (len(PSD_TERMS), n_wl, n_k) azimuthal averages of each term's OPD
    PSD [m^2 / (cycles/m)^2]) of ``config`` at ``wavelengths_m`` (the R-WFS one included: its DAR
    and chromatism are 0), on the axis of :class:`~ristretto_grid.optics.spatial_psd.SpatialPsd`
    (same grid, same annuli).

    The model of the same configuration as the end-to-end run: with ``ablation.ideal_sensor``
    the sensors have no aliasing (the term is 0) and, without ``ablation.ideal_sensor_noise``,
    no noise; the other ablations are not modelled."""
    c = resolve(config).config
    c = dataclasses.replace(c, piaan=dataclasses.replace(c.piaan, wavelengths_m=[float(w) for w in wavelengths_m]))
    model = FourierModel(c, _validated=True)            # psd_terms needs no PIAAN coupling
    tps = model.psd_terms()
    if c.ablation.ideal_sensor:
        tps["aliasing"][:] = 0.0
        if not c.ablation.ideal_sensor_noise:
            tps["noise"][:] = 0.0
    tps["total"] = sum(tps[name] for name in TERMS)
    kc = model.grid.k * model.diameter_m
    k, _ = azimuthal_average(tps["total"][0], kc, step_cycles)
    prof = np.array([[azimuthal_average(tps[name][i], kc, step_cycles)[1] for i in range(len(wavelengths_m))]
                     for name in PSD_TERMS])
    return k, prof


# ---------------------------------------------------------------------- instrument part
@lru_cache(maxsize=8)
def _zernike_s2(n_px: int, phase_shift_rad: float, dot_diameter_lod: float) -> float:
    p = np.asarray(make_pupil(n_px).transmission).reshape(n_px, n_px)
    return terms.zernike_sensitivity2(p, phase_shift_rad, dot_diameter_lod)


def _coupling_key(c: RunConfig) -> str:
    return json.dumps({"pupil_px": int(c.fidelity.pupil_px), "piaan": to_plain(c.piaan)},
                      sort_keys=True, default=float)


def instrument_coupling(config: Any) -> CoherenceCoupling:
    """The coherence coupling of the PIAAN of ``config`` (built once per process and design,
    kept on disk by :func:`ristretto_grid.cache.cached_arrays`)."""
    return _coupling_cached(_coupling_key(as_structured(config)))


#: Bump when the coupling construction changes (invalidates the disk cache).
_COUPLING_VERSION = 1


@lru_cache(maxsize=4)
def _coupling_cached(key: str) -> CoherenceCoupling:
    """PIAAN coherence coupling, from the on-disk cache (``ristretto_grid.cache``) or built."""
    k = json.loads(key)

    def build() -> Dict[str, np.ndarray]:
        ifu = PiaanIFU.from_config(PiaanConfig(**k["piaan"]), make_pupil(int(k["pupil_px"])))
        cc = from_piaan(ifu)
        return {"star_corr": cc.star_corr, "planet_corr": cc.planet_corr, "pupil_corr": cc.pupil_corr,
                "norm": np.array(cc.norm), "wavelengths_m": cc.wavelengths_m}

    arr = cached_arrays("fourier-coupling", {"key": k, "version": _COUPLING_VERSION}, build)
    return CoherenceCoupling(wavelengths_m=arr["wavelengths_m"], star_corr=arr["star_corr"],
                             planet_corr=arr["planet_corr"], norm=float(arr["norm"]),
                             pupil_corr=arr["pupil_corr"],
                             description="PIAAN (ristretto_grid.piaan.PiaanIFU overlap weights)")


def prepare_instrument(config: Any) -> CoherenceCoupling:
    """Build (and keep in the process) the PIAAN coupling of ``config``; the sweep's prepare hook."""
    return instrument_coupling(config)


# ---------------------------------------------------------------------- run function
def simulate_fourier(config: ConfigLike, *, progress: Any = None) -> xr.Dataset:
    """Fourier model of one run config -> record Dataset (same schema as the e2e record).

    The run function of ``model=fourier`` sweeps: ``ristretto_grid.fourier.model:simulate_fourier``.
    A loop that is unstable (gain/delay) gives ``status='diverged'``; an exception inside the
    model ``status='failed'`` (configuration errors still raise). Extra variable:
    ``wfe_term_nm`` (term, wavelength). ``progress`` is accepted and ignored.
    """
    spec = resolve(config)                    # validated once, with its identities
    c = spec.config
    wl = list(c.piaan.wavelengths_m)
    attrs = {"run_id": spec.run_id, "instrument_id": spec.instrument_id, "model": "fourier",
             "seed": int(c.seed), "host": socket.gethostname(), "pid": os.getpid()}
    t_start = time.time()
    tc = time.perf_counter()
    try:
        model = FourierModel(c, _validated=True)
        ok, why = model.stable()
        if not ok:
            return record.failed_record(record.STATUS_DIVERGED, why, wl, attrs={**attrs, "start_time": t_start})
        cal = 0.0
        if c.piaan.enabled:
            t1 = time.perf_counter()
            model.coupling
            cal = time.perf_counter() - t1
        tw = time.perf_counter()
        res = model.evaluate()
        wall = time.perf_counter() - tw
    except ConfigError:
        raise
    except Exception as exc:  # the model failed: stored as such, never as numbers
        return record.failed_record(record.STATUS_FAILED, f"{type(exc).__name__}: {exc}", wl,
                                    extra={"wall_s": time.perf_counter() - tc},
                                    attrs={**attrs, "start_time": t_start})
    return result_to_record(res, attrs={**attrs, "start_time": t_start, "end_time": time.time()},
                            wall_s=wall, calibration_s=cal)


def result_to_record(res: FourierResult, attrs: Optional[Mapping[str, Any]] = None,
                     wall_s: float = float("nan"), calibration_s: float = float("nan")) -> xr.Dataset:
    """Record Dataset of a :class:`FourierResult` (``record.make_record`` names and units)."""
    i0 = int(res.info.get("lambda0_index", 0))
    vals: Dict[str, Any] = {
        "rho_star": res.rho_star, "rho_planet": res.rho_planet, "strehl": res.strehl,
        "wfe_nm": float(res.wfe_nm[i0]), "wfe_low_order_nm": float(res.wfe_low_order_nm[i0]),
        "wfe_open_loop_nm": res.wfe_open_loop_nm,
        "wfe_term_nm": np.stack([res.wfe_terms_nm[t] for t in TERMS]),
        "status": record.STATUS_OK, "reason": "", "wall_s": wall_s, "calibration_s": calibration_s,
    }
    coords: Dict[str, Any] = {}
    if res.psf_730 is not None:
        vals["psf_730"] = res.psf_730
        coords["psf_y"] = res.psf_axis_lod
        coords["psf_x"] = res.psf_axis_lod
    a = dict(attrs or {})
    a.update({f"fourier_{k}": (float(v) if isinstance(v, (int, float, np.floating)) else str(v))
              for k, v in res.info.items()})
    return record.make_record(vals, res.wavelengths_m, coords=coords, attrs=a)
