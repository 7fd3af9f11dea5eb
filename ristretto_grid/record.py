"""The per-run record: one place that defines variable names, dims, units and long names.

A run returns an :class:`xarray.Dataset` with the variables below; the store, the
Fourier model, the plots and the comparison all read names from here.

Dimensions
----------
``fiber``       7 fibers of the IFU: 0 is the central (on-star) fiber, 1-6 the outer ring
``wavelength``  science wavelengths [m]
``time``        decimated time series [s]
``mode``        controlled KL modes (1-based index)
``psf_y``, ``psf_x``  long-exposure PSF pixels [lambda/D at 730 nm]
``focal_y``, ``focal_x``  science focal-plane pixels [lambda0/D, lambda0 = 730 nm], one grid
                for every wavelength (fixed in angle; optics/coronagraph.py)
``spatial_freq``  spatial frequency of the residual PSDs [cycles per pupil]; ``psd_kx``,
                ``psd_ky`` those of the 2-D PSD; ``psd_wavelength`` their wavelength rows [m]
``psd_term``    the Fourier model's error terms and their total
``separation``  separation of the contrast curves' annuli [lambda0/D]; at wavelength lambda it
                is separation * lambda0 / lambda in lambda/D
``telemetry_time``  times of the telemetry samples [s] (``record.telemetry``: every
                ``record.telemetry_every_frames`` frames of the whole run)
``telemetry_mode``  basis modes of the telemetry (1-based: KL modes, then the petal modes
                after them when ``xao.petal_modes > 0``)

Status values: ``ok``, ``diverged``, ``failed`` (raised an error). A run that is not ``ok``
carries NaN in every number; its ``reason`` says why.
"""
from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Sequence, Tuple

import numpy as np
import xarray as xr

N_FIBERS = 7
STATUS_OK = "ok"
STATUS_DIVERGED = "diverged"
STATUS_FAILED = "failed"
STATUSES = (STATUS_OK, STATUS_DIVERGED, STATUS_FAILED)

#: Requirements of the science case (SPEC introduction).
RHO_STAR_REQUIREMENT = 1e-4
RHO_PLANET_REQUIREMENT = 0.5

#: KL mode ranges (1-based, inclusive) of the temporal PSDs' ``mode_bin`` (clipped to the KL
#: modes); a run with petal modes (``xao.petal_modes > 0``) has a last bin ``petal`` of them.
TEMPORAL_MODE_BINS = ((1, 10), (11, 100), (101, 1000))

#: Along ``psd_term`` of ``fourier_psd``: the Fourier model's error terms and their sum.
PSD_TERMS = ("fitting", "aliasing", "servo_lag", "noise", "dar", "chromatism", "servo_dar", "total")

# name: (dims, units, long_name)
VARIABLES: Dict[str, Tuple[Tuple[str, ...], str, str]] = {
    "rho_star": (("fiber", "wavelength"), "1", "fraction of the star's light coupled into the fiber (long exposure)"),
    "rho_planet": (("fiber", "wavelength"), "1", "fraction of the planet's light coupled into the fiber it is centred on (long exposure)"),
    "rho_star_mean": ((), "1", "rho_star averaged over the outer fibers and the science wavelengths"),
    "rho_planet_mean": ((), "1", "rho_planet averaged over the outer fibers and the science wavelengths"),
    "relative_integration_time": ((), "1", "integration time for a given SNR relative to the requirement, (rho_star/1e-4)*(0.5/rho_planet)^2"),
    "strehl": (("wavelength",), "1", "long-exposure Strehl ratio (Marechal, from the residual phase variance)"),
    "wfe_nm": ((), "nm", "residual wavefront error RMS after convergence"),
    "wfe_low_order_nm": ((), "nm", "residual wavefront error RMS within 3 cycles per pupil, after convergence"),
    "wfe_open_loop_nm": ((), "nm", "turbulent wavefront error RMS before correction (time average)"),
    "wfe_nm_t": (("time",), "nm", "residual wavefront error RMS (decimated time series)"),
    "wfe_low_order_nm_t": (("time",), "nm", "low-order residual wavefront error RMS (decimated time series)"),
    "mode_residual_var": (("mode",), "nm2", "residual variance per controlled KL mode after convergence"),
    "psf_730": (("psf_y", "psf_x"), "1", "long-exposure PSF at 730 nm, normalised to the peak of the unaberrated PSF"),
    "psf": (("wavelength", "focal_y", "focal_x"), "1", "long-exposure PSF per science wavelength on the common angular grid, normalised to the peak of that wavelength's unaberrated PSF"),
    "psf_coronagraph": (("wavelength", "focal_y", "focal_x"), "1", "long-exposure perfect-coronagraph PSF (each frame's field minus its projection on the unaberrated pupil field) per science wavelength, normalised to the peak of that wavelength's unaberrated PSF"),
    "contrast_mean": (("wavelength", "separation"), "1", "azimuthal mean of psf_coronagraph in annuli of 0.5 lambda0/D (raw contrast)"),
    "contrast_std": (("wavelength", "separation"), "1", "azimuthal standard deviation of psf_coronagraph in annuli of 0.5 lambda0/D"),
    "contrast_max": (("wavelength", "separation"), "1", "azimuthal maximum of psf_coronagraph in annuli of 0.5 lambda0/D"),
    "contrast_2lod": ((), "1", "contrast_mean at the fibers' 2 lambda0/D, averaged over the science wavelengths"),
    "residual_psd": (("psd_wavelength", "spatial_freq"), "m4", "azimuthal average of the long-exposure spatial PSD of the residual OPD, in m^2 per (cycles/m)^2 (optics/spatial_psd.py)"),
    "residual_psd_2d": (("psd_wavelength", "psd_ky", "psd_kx"), "m4", "long-exposure 2-D spatial PSD of the residual OPD, in m^2 per (cycles/m)^2, |kx|, |ky| <= 32 cycles per pupil"),
    "fourier_psd": (("psd_term", "psd_wavelength", "spatial_freq"), "m4", "azimuthal average of the Fourier model's OPD PSD per error term of the same configuration (psd_term: fitting, aliasing, servo_lag, noise, dar, chromatism, servo_dar, total), in m^2 per (cycles/m)^2, on the axis of residual_psd"),
    "temporal_psd": (("mode_bin", "temporal_freq"), "m2 Hz-1", "temporal PSD of the loop's modal measurements (the sensors' estimate of the residual, unit-RMS KL modes) after convergence, mean over the modes of the bin (Welch, 128-frame Hann segments)"),
    "rejection2": (("mode_bin", "temporal_freq"), "1", "closed-loop rejection |E(f)|^2 of the integrator with the modes' final gains, mean over the bin's modes"),
    "telemetry_residual": (("telemetry_time", "telemetry_mode"), "m", "modal residual at the R-WFS wavelength: pupil-weighted projection of the residual OPD on the unit-RMS modes (telemetry, float32)"),
    "telemetry_hodm": (("telemetry_time", "telemetry_mode"), "m", "HODM modal command acting during the frame (the law's output delay_frames earlier, this frame's with ablation.lag_free; before the stroke clipping; telemetry, float32)"),
    "telemetry_lodm": (("telemetry_time", "telemetry_mode"), "m", "LODM shape projected on the modes during the frame (telemetry, float32; pseudo-open loop = residual + hodm + lodm)"),
    "telemetry_rwfs": (("telemetry_time", "telemetry_mode"), "m", "R-WFS modal measurement of the frame (the modulated bootstrap sensor during an acquisition; NaN: mode not measured; telemetry, float32)"),
    "telemetry_bwfs": (("telemetry_time", "telemetry_mode"), "m", "B-WFS modal measurement of the frame (NaN: mode not measured, before the hand-over; telemetry, float32)"),
    "hodm_clipped": ((), "1", "mean number of HODM actuators clipped at the stroke per frame"),
    "t_bwfs_switch_s": ((), "s", "time the B-WFS took its modes (NaN: never, its optical gain stayed below the gate)"),
    "gain_rwfs": (("mode",), "1", "loop gain of each KL mode on the R-WFS at the end of the run (xao.gain_mode=optimized: the optimized ones)"),
    "gain_bwfs": (("mode",), "1", "loop gain of each KL mode on the B-WFS at the end of the run (NaN outside its modes)"),
    "n_dead_actuators": ((), "1", "HODM actuators dead (stuck) in the run; device indices in the record attribute dead_actuators"),
    "n_relocks": ((), "1", "re-acquisitions of the unmodulated pyramid on its modulated bootstrap sensor"),
    "rwfs_modulated_fraction": ((), "1", "fraction of frames the R-WFS ran modulated (bootstrap and re-acquisitions)"),
    "status": ((), "", "run status: ok, diverged or failed"),
    "reason": ((), "", "why a run is not ok (empty when ok)"),
    "t_end_s": ((), "s", "simulated time reached (earlier than the duration when the run stopped early)"),
    "t_converged_s": ((), "s", "start of the averaging window of the long-exposure quantities"),
    "wall_s": ((), "s", "wall-clock time of the run, calibration excluded"),
    "calibration_s": ((), "s", "wall-clock time spent building or loading the instrument"),
    "ms_per_frame": ((), "ms", "wall-clock time per closed-loop frame"),
    "lwe_fit_residual_nm": ((), "nm", "RMS of what the HODM cannot fit of the low-wind effect alone (least squares over the pupil; runs with LWE only)"),
    "rho_star_lwe_fit": (("fiber", "wavelength"), "1", "star leak of the HODM's fit residual of the low-wind effect alone: the floor of rho_star on it (runs with LWE only)"),
    "rho_star_lwe_fit_mean": ((), "1", "rho_star_lwe_fit averaged over the outer fibers and the science wavelengths"),
    "wfe_term_nm": (("term", "wavelength"), "nm", "residual wavefront error RMS per error term of the Fourier model; along term: fitting, aliasing, servo_lag, noise, dar (DAR alone, perfect temporal response), chromatism, servo_dar (lag x DAR cross-term, signed: sign(v) sqrt(|v|), negative where it lowers the variance)"),
}

COORDS: Dict[str, Tuple[Tuple[str, ...], str, str]] = {
    "fiber": (("fiber",), "1", "fiber index (0 central, 1-6 outer)"),
    "fiber_is_central": (("fiber",), "1", "true for the central (on-star) fiber"),
    "fiber_angle_deg": (("fiber",), "degree", "position angle of the fiber on the sky"),
    "wavelength": (("wavelength",), "m", "science wavelength"),
    "time": (("time",), "s", "simulated time"),
    "mode": (("mode",), "1", "KL mode index (1-based)"),
    # units "1": lambda/D is not a unit CF tools (UDUNITS) accept; the long_name says it
    "psf_y": (("psf_y",), "1", "PSF coordinate at 730 nm, in units of lambda/D (730 nm / 8 m)"),
    "psf_x": (("psf_x",), "1", "PSF coordinate at 730 nm, in units of lambda/D (730 nm / 8 m)"),
    "focal_y": (("focal_y",), "1", "science focal-plane coordinate, in units of lambda0/D (730 nm / 8 m) at every wavelength"),
    "focal_x": (("focal_x",), "1", "science focal-plane coordinate, in units of lambda0/D (730 nm / 8 m) at every wavelength"),
    "focal_mas": (("focal_x",), "mas", "science focal-plane coordinate (focal_x and focal_y) in milliarcseconds"),
    "spatial_freq": (("spatial_freq",), "1", "spatial frequency of the residual PSDs, in cycles per pupil (8 m)"),
    "psd_wavelength": (("psd_wavelength",), "m", "wavelength row of the residual PSDs: the R-WFS one and the science one closest to 730 nm"),
    "psd_kx": (("psd_kx",), "1", "spatial frequency along x of residual_psd_2d, in cycles per pupil"),
    "psd_ky": (("psd_ky",), "1", "spatial frequency along y of residual_psd_2d, in cycles per pupil"),
    "psd_term": (("psd_term",), "", "error term of the Fourier model (total: their sum)"),
    "temporal_freq": (("temporal_freq",), "Hz", "temporal frequency of the temporal PSDs"),
    "mode_bin": (("mode_bin",), "", "range of KL modes (1-based) of a temporal-PSD bin, or petal (the petal modes)"),
    "telemetry_time": (("telemetry_time",), "s", "simulated time of a telemetry sample"),
    "telemetry_mode": (("telemetry_mode",), "1", "basis mode of the telemetry (1-based; KL modes, then the petal modes)"),
    "separation": (("separation",), "1", "separation from the star of the contrast curves, in units of lambda0/D (730 nm / 8 m)"),
    "separation_mas": (("separation",), "mas", "separation from the star of the contrast curves in milliarcseconds"),
}

#: Variables every record has (the rest are optional extras of the e2e model).
SCALAR_NUMBERS = ("rho_star_mean", "rho_planet_mean", "relative_integration_time", "wfe_nm",
                  "wfe_low_order_nm")


def relative_integration_time(rho_star: float, rho_planet: float) -> float:
    """Integration time to a given SNR relative to the requirement (SPEC introduction)."""
    if not np.isfinite(rho_star) or not np.isfinite(rho_planet) or rho_planet <= 0:
        return float("nan")
    return float((rho_star / RHO_STAR_REQUIREMENT) * (RHO_PLANET_REQUIREMENT / rho_planet) ** 2)


def _outer_mean(rho: Any) -> float:
    """Mean over the outer fibers (1-6) and all wavelengths; NaN when nothing is finite."""
    a = np.asarray(rho, dtype=float)[1:]
    return float(np.mean(a[np.isfinite(a)])) if np.isfinite(a).any() else float("nan")


def fiber_coords() -> Dict[str, Any]:
    angles = np.array([np.nan] + [60.0 * k for k in range(6)])
    return {
        "fiber": np.arange(N_FIBERS),
        "fiber_is_central": ("fiber", np.arange(N_FIBERS) == 0),
        "fiber_angle_deg": ("fiber", angles),
    }


def _attrs(name: str, table: Mapping) -> Dict[str, str]:
    _, units, long_name = table[name]
    return {"units": units, "long_name": long_name}


def make_record(values: Mapping[str, Any], wavelengths_m: Sequence[float],
                coords: Optional[Mapping[str, Any]] = None,
                attrs: Optional[Mapping[str, Any]] = None) -> xr.Dataset:
    """Build a record Dataset from ``values`` (name -> array), adding units and long names.

    Unknown names raise ``KeyError`` so that every stored variable is documented here.
    ``rho_star_mean``, ``rho_planet_mean`` and ``relative_integration_time`` are derived
    from ``rho_star``/``rho_planet`` when not given.
    """
    values = dict(values)
    if "rho_star" in values and "rho_star_mean" not in values:
        values["rho_star_mean"] = _outer_mean(values["rho_star"])
    if "rho_star_lwe_fit" in values and "rho_star_lwe_fit_mean" not in values:
        values["rho_star_lwe_fit_mean"] = _outer_mean(values["rho_star_lwe_fit"])
    if "rho_planet" in values and "rho_planet_mean" not in values:
        values["rho_planet_mean"] = _outer_mean(values["rho_planet"])
    if "relative_integration_time" not in values and "rho_star_mean" in values:
        values["relative_integration_time"] = relative_integration_time(
            values["rho_star_mean"], values.get("rho_planet_mean", np.nan))
    data_vars = {}
    for name, val in values.items():
        if name not in VARIABLES:
            raise KeyError(f"record variable {name!r} is not defined in record.VARIABLES")
        dims = VARIABLES[name][0]
        arr = np.asarray(val)
        if arr.ndim != len(dims):
            raise ValueError(f"record variable {name!r} has {arr.ndim} dims, expected {dims}")
        data_vars[name] = xr.Variable(dims, arr, attrs=_attrs(name, VARIABLES))
    c = dict(fiber_coords())
    c["wavelength"] = np.asarray(wavelengths_m, dtype=float)
    if coords:
        c.update(coords)
    ds = xr.Dataset(data_vars, coords=c, attrs=dict(attrs or {}))
    for name in ds.coords:
        if name in COORDS:
            ds.coords[name].attrs.update(_attrs(name, COORDS))
    return ds


def failed_record(status: str, reason: str, wavelengths_m: Sequence[float],
                  extra: Optional[Mapping[str, Any]] = None,
                  attrs: Optional[Mapping[str, Any]] = None) -> xr.Dataset:
    """Record of a run that did not produce numbers: NaN couplings, the status and reason."""
    if status not in (STATUS_DIVERGED, STATUS_FAILED):
        raise ValueError(f"status {status!r} is not a failure status")
    nw = len(wavelengths_m)
    vals: Dict[str, Any] = {
        "rho_star": np.full((N_FIBERS, nw), np.nan),
        "rho_planet": np.full((N_FIBERS, nw), np.nan),
        "strehl": np.full(nw, np.nan),
        "wfe_nm": np.nan, "wfe_low_order_nm": np.nan,
        "status": status, "reason": str(reason),
    }
    vals.update(extra or {})
    return make_record(vals, wavelengths_m, attrs=attrs)
