"""Build a wavefront sensor from its config group (``xao.rwfs`` / ``xao.bwfs``, SPEC section 3).

``wfs_cfg`` is a :class:`ristretto_grid.config.WFSConfig` (the R-WFS and B-WFS schemas both
have every field, so either sensor can be of either type; nothing falls back to a default
here). Pyramid: ``sides``, ``modulation_lod``, ``modulation_steps``, ``polychromatic``,
``n_wavelengths``, ``band_m``; zernike: ``phase_shift_rad``, ``dot_diameter_lod``; both:
``wavelength_m``, ``valid_threshold``. A polychromatic pyramid sums ``n_wavelengths``
equal-photon sub-bands of ``band_m``, each at its centre wavelength.
"""
from __future__ import annotations

import numpy as np

from ..config import WFSConfig
from .base import IntensityWFS
from .pyramid import PyramidWFS
from .zernike import ZernikeWFS


#: The fields of a WFSConfig that each sensor type reads (its optics; the calibration cache key).
OPTICS_FIELDS = {
    "pyramid": ("type", "wavelength_m", "band_m", "sides", "modulation_lod", "modulation_steps",
                "polychromatic", "n_wavelengths", "valid_threshold"),
    "zernike": ("type", "wavelength_m", "band_m", "phase_shift_rad", "dot_diameter_lod", "valid_threshold"),
}


def optics_dict(wfs_cfg: WFSConfig) -> dict:
    """The optics of a sensor config: the fields its type reads (:data:`OPTICS_FIELDS`)."""
    if wfs_cfg.type not in OPTICS_FIELDS:
        raise ValueError(f"type={wfs_cfg.type!r}: unknown WFS type (pyramid | zernike)")
    out = {}
    for k in OPTICS_FIELDS[wfs_cfg.type]:
        v = getattr(wfs_cfg, k)
        out[k] = list(v) if isinstance(v, (list, tuple)) else v
    return out


def band_wavelengths(band_m, n_wavelengths: int) -> np.ndarray:
    """Centres [m] of ``n_wavelengths`` equal sub-bands of ``band_m = [lo, hi]``."""
    lo, hi = float(band_m[0]), float(band_m[1])
    k = int(n_wavelengths)
    return lo + (hi - lo) * (np.arange(k) + 0.5) / k


def make_wfs(wfs_cfg: WFSConfig, pupil, n_subap: int, pyramid_padding: int) -> IntensityWFS:
    """The sensor described by ``wfs_cfg`` (a ``WFSConfig``) on ``pupil`` with ``n_subap``
    pixels across a pupil image."""
    c = wfs_cfg
    lam = float(c.wavelength_m)
    if c.type == "pyramid":
        poly = band_wavelengths(c.band_m, c.n_wavelengths) if c.polychromatic else None
        return PyramidWFS(pupil, wavelength_m=lam, n_subap=n_subap, sides=int(c.sides),
                          modulation_lod=float(c.modulation_lod), modulation_steps=int(c.modulation_steps),
                          padding=int(pyramid_padding), polychromatic_wavelengths_m=poly,
                          valid_threshold=float(c.valid_threshold))
    if c.type == "zernike":
        return ZernikeWFS(pupil, wavelength_m=lam, n_subap=n_subap, phase_shift_rad=float(c.phase_shift_rad),
                          dot_diameter_lod=float(c.dot_diameter_lod), valid_threshold=float(c.valid_threshold))
    raise ValueError(f"type={c.type!r}: unknown WFS type (pyramid | zernike)")
