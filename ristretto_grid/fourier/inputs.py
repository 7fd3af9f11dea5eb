"""Physical inputs of the Fourier model taken from the rest of the project: the turbulent
layers of a condition and the air refraction (SPEC section 1).

The Fourier model needs, for one run config, the layers along the line of sight (distance,
Cn2 fraction, wind vector), r0 at 500 nm along the line of sight, the air refractivity
``n - 1`` at any wavelength (site conditions) and the differential-refraction pupil shift of
each layer between two wavelengths. These come from :mod:`ristretto_grid.optics.atmosphere`
and :mod:`ristretto_grid.optics.refraction` (the same functions as the end-to-end model);
this module only adapts their output to plain arrays (:class:`Layers`), reading the
structured blocks of a :class:`~ristretto_grid.config.RunConfig`.

Conventions: SI units; heights are altitudes above the site at zenith, ``distances_m`` the
distances along the line of sight (``h * airmass``); wind directions in degrees from the
pupil +x axis towards +y; ``weights`` sum to 1. r0 is at 500 nm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..config import AtmosphereConfig, RunConfig
from ..optics import atmosphere as atm
from ..optics.refraction import Site, dar_shift_m

@dataclass(frozen=True)
class Layers:
    """Turbulent layers of a run, as seen along the line of sight."""

    heights_m: np.ndarray        # altitude above the site (zenith) [m]
    distances_m: np.ndarray      # distance along the line of sight, h * airmass [m]
    weights: np.ndarray          # Cn2 fractions (sum 1)
    vx_mps: np.ndarray           # wind vector in the pupil plane [m/s]
    vy_mps: np.ndarray
    r0_500_m: float              # Fried parameter at 500 nm along the line of sight [m]
    outer_scale_m: float
    airmass: float

    @property
    def speeds_mps(self) -> np.ndarray:
        return np.hypot(self.vx_mps, self.vy_mps)

    @property
    def v_eff_mps(self) -> float:
        """5/3-moment effective wind speed ``(sum w v^(5/3))^(3/5)``."""
        return float(np.sum(self.weights * self.speeds_mps ** (5 / 3)) ** 0.6)

    @property
    def zenith_rad(self) -> float:
        return float(np.arccos(1.0 / self.airmass))


def layers_from_config(c: RunConfig) -> Layers:
    """Layers of the run config ``c`` (SPEC section 1 scaling rules), from
    :mod:`ristretto_grid.optics.atmosphere`: the profile (winds interpolated where it has
    none), every speed scaled by ``condition.wind_mps / v_eff``, r0 = 0.976 * 500 nm / seeing
    times ``airmass**(-3/5)``, distances ``h * airmass``, winds unchanged by the airmass.
    """
    airmass = float(c.airmass)
    prof = atm.condition_profile(c.atmosphere, c.condition)
    v = prof.velocities_mps
    return Layers(heights_m=np.asarray(prof.heights_m, dtype=float),
                  distances_m=np.asarray(prof.heights_m, dtype=float) * airmass,
                  weights=np.asarray(prof.fractions, dtype=float), vx_mps=v[:, 0], vy_mps=v[:, 1],
                  r0_500_m=atm.r0_m(float(c.condition.seeing_arcsec), airmass=airmass),
                  outer_scale_m=float(c.atmosphere.outer_scale_m), airmass=airmass)


# ------------------------------------------------------------------------------ refraction
def _site(a: AtmosphereConfig) -> Site:
    return Site(pressure_pa=float(a.pressure_hpa) * 100.0,
                temperature_k=float(a.temperature_c) + 273.15,
                relative_humidity=float(a.relative_humidity), co2_ppm=float(a.co2_ppm))


def refractivity(wavelength_m: float, a: AtmosphereConfig) -> float:
    """Air refractivity ``n - 1`` at ``wavelength_m`` for the site conditions of the ``atmosphere``
    block ``a`` (Ciddor 1996, :func:`ristretto_grid.optics.refraction.air_index`)."""
    return float(_site(a).index(wavelength_m)) - 1.0


def dar_shifts_m(layers: Layers, wfs_wavelength_m: float, sci_wavelength_m: float,
                 a: AtmosphereConfig) -> np.ndarray:
    """Footprint of the science beam minus that of the WFS beam at each layer [m], (n_layers, 2).

    ``Delta(h) = [n(lambda_sci) - n(lambda_wfs)] tan z sec z H_eff(h)``
    (:func:`ristretto_grid.optics.refraction.dar_shift_m`, SPEC section 1) along the
    parallactic direction ``atmosphere.parallactic_angle_deg`` of the pupil plane (the
    convention of :class:`ristretto_grid.optics.atmosphere.Atmosphere`: wavelength ``lambda``
    sees the layer at ``x + Delta_lambda``); zero when ``atmosphere.chromatic_shift`` is false.
    """
    n = layers.heights_m.size
    if not a.chromatic_shift or layers.airmass <= 1.0:
        return np.zeros((n, 2))
    s = np.asarray(dar_shift_m(layers.heights_m, sci_wavelength_m, wfs_wavelength_m, layers.zenith_rad,
                               site=_site(a), density_weighted=bool(a.density_weighted_height)),
                   dtype=float).reshape(n)
    pa = np.deg2rad(float(a.parallactic_angle_deg))
    return np.stack([s * np.cos(pa), s * np.sin(pa)], axis=1)
