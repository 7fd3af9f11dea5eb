"""Projection of the Fourier model's residual PSD onto KL-mode bins.

KL modes of the HODM are ordered by spatial frequency: mode ``n`` sits near the radius
``k_n = sqrt(n / (pi A))`` that encloses ``n`` degrees of freedom of a pupil of area ``A``
(:func:`ristretto_grid.fourier.terms.mode_radius`). The variance of a PSD in the annulus
``k_{n0-1} <= |k| < k_{n1}`` is then the model's counterpart of the sum of the e2e per-mode
residual variances (the record's ``mode_residual_var``) over modes ``n0..n1``. The
correspondence is statistical (a KL mode mixes neighbouring frequencies and the pupil's
obstruction and spiders spread them), so compare bins of several modes, not single modes.
Power outside the last mode's radius (fitting, beyond the controlled modes) has no KL mode.
"""
from __future__ import annotations

from typing import Dict, Optional, Sequence

import numpy as np

from .psd import FrequencyGrid
from .terms import mode_radius


def mode_bin_edges(n_modes: int, edges: Sequence[int] = (1, 11, 101, 401)) -> list:
    """``[(first, last), ...]`` 1-based inclusive mode ranges from first-mode ``edges`` up to ``n_modes``."""
    e = [int(v) for v in edges if int(v) <= n_modes] + [int(n_modes) + 1]
    return [(a, b - 1) for a, b in zip(e[:-1], e[1:]) if b > a]


def psd_in_mode_bins(psd: np.ndarray, grid: FrequencyGrid, diameter_m: float,
                     bins: Sequence[tuple], pupil_area_m2: Optional[float] = None) -> np.ndarray:
    """Variance [PSD units x (cycles/m)^2, i.e. m^2 for an OPD PSD] of ``psd`` (..., n, n) in the
    annulus of each 1-based inclusive mode range ``(first, last)``; shape ``psd.shape[:-2] + (n_bins,)``."""
    k = grid.k
    out = []
    for a, b in bins:
        m = (k >= mode_radius(a - 1, diameter_m, pupil_area_m2)) & (k < mode_radius(b, diameter_m, pupil_area_m2))
        out.append(psd[..., m].sum(axis=-1) * grid.dk ** 2)
    return np.stack(out, axis=-1)


def terms_in_mode_bins(terms_psd: Dict[str, np.ndarray], grid: FrequencyGrid, diameter_m: float,
                       bins: Sequence[tuple], pupil_area_m2: Optional[float] = None) -> Dict[str, np.ndarray]:
    """:func:`psd_in_mode_bins` of every term of :attr:`FourierResult.terms_psd` (term -> (n_wl, n_bins))."""
    return {name: psd_in_mode_bins(p, grid, diameter_m, bins, pupil_area_m2) for name, p in terms_psd.items()}


def model_in_mode_bins(model, result, bins: Sequence[tuple]) -> Dict[str, np.ndarray]:
    """:func:`terms_in_mode_bins` of a :class:`FourierModel` and its :class:`FourierResult` (its grid,
    diameter and pupil area)."""
    return terms_in_mode_bins(result.terms_psd, model.grid, model.diameter_m, bins, model.pupil_area_m2)


def e2e_in_mode_bins(mode_residual_var: np.ndarray, bins: Sequence[tuple]) -> np.ndarray:
    """Sum of per-mode variances over each 1-based inclusive mode range (same units as the input)."""
    v = np.asarray(mode_residual_var)
    return np.array([v[a - 1:b].sum() for a, b in bins])
