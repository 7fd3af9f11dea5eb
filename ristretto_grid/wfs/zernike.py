"""Zernike wavefront sensor: a phase-shifting focal-plane dot (SPEC section 3, B-WFS).

Optics
------
A focal-plane mask that delays the light inside a dot of diameter ``d`` lambda/D by
``theta`` (pi/8 for the B-WFS, generic). With ``E`` the pupil field
(``t exp(2 pi i opd / lambda)``), ``F`` the Fourier transform and ``1_dot`` the dot, the
re-imaged pupil field is

    E_out = F^-1[(1 + (e^{i theta} - 1) 1_dot) F[E]] = E - (1 - e^{i theta}) b,
    b = F^-1[1_dot F[E]]  (the dot-filtered field),

so only the light inside the dot has to be propagated: ``b`` is computed with separable
matrix Fourier transforms onto an ``m x m`` grid spanning the dot (``m = dot_samples``
points across ``d``, weights = the dot's area fraction in each cell from a supersampled
circle), with precomputed complex64 matrices: ``b = B (W o (A E A^T)) B^T``. The output is
evaluated on the pupil grid itself (the detector sees the ``n x n`` box spanning D; the
small part of ``b`` that falls outside it is lost), binned to ``n_subap``, normalised to
the incident photons (sum slightly below 1).

Small-phase response (derivation for the tests): with ``P`` the pupil amplitude and a
phase ``phi`` whose spectrum lies outside the dot (so ``b`` stays the flat-wavefront
``b0``, real for a symmetric pupil),
``I = |P e^{i phi} - (1 - e^{i theta}) b0|^2
    = P^2 + 2 b0^2 (1 - cos theta) - 2 P b0 (1 - cos theta) + 2 P b0 sin(theta) phi + O(phi^2)``,
i.e. ``dI/dphi = 2 P b0 sin(theta)``. For a clear circular pupil (``P = 1``) and a dot of
diameter ``d`` lambda/D, ``b0(r) = pi int_0^{d/2} J1(pi u) J0(2 pi u r / D) du``
(Hankel transform of the Airy amplitude), ``b0(0) = 1 - J0(pi d / 2)`` (0.61 for
d = 1.06). The pi/8 to pi/2 response ratio is ``sin(pi/8) = 0.383``.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np
from scipy.special import j0, j1

from .base import IntensityWFS, _accumulate_abs2_binned, pupil_field


def _dot_weights(m: int, supersampling: int = 16) -> np.ndarray:
    """Area fraction of each of ``m x m`` cells (spanning [-1/2, 1/2]^2) inside a disc of diameter 1."""
    s = supersampling
    sub = (np.arange(m * s) + 0.5) / (m * s) - 0.5
    inside = (sub[:, None] ** 2 + sub[None, :] ** 2) <= 0.25
    return inside.reshape(m, s, m, s).mean(axis=(1, 3))


class ZernikeWFS(IntensityWFS):
    """Zernike WFS with a dot of ``dot_diameter_lod`` lambda/D shifting the phase by ``phase_shift_rad``.

    Parameters
    ----------
    pupil : Pupil
    wavelength_m : float
        sensing wavelength [m] (the dot size and shift are given at this wavelength).
    n_subap : int
        detector pixels across the pupil (must divide ``pupil.n_px``).
    phase_shift_rad : float
        phase delay of the dot [rad] (pi/8 B-WFS default; pi/2 the classical Zernike).
    dot_diameter_lod : float
        dot diameter [lambda/D].
    dot_samples : int or None
        MFT points across the dot (None: 32; ``b`` then matches the analytic clear-pupil
        value to 1.6e-4, 3e-4 of its peak, at 120 px).
    valid_threshold : float
        minimum illuminated fraction of a subaperture for its pixel to be valid.
    """

    def __init__(self, pupil, wavelength_m: float = 925e-9, n_subap: int = 60,
                 phase_shift_rad: float = math.pi / 8, dot_diameter_lod: float = 1.06,
                 dot_samples: Optional[int] = None, valid_threshold: float = 0.5):
        n = self._init_geometry(pupil, wavelength_m, n_subap)
        if dot_diameter_lod <= 0:
            raise ValueError(f"dot_diameter_lod={dot_diameter_lod}: must be > 0")
        self.phase_shift_rad = float(phase_shift_rad)
        self.dot_diameter_lod = float(dot_diameter_lod)
        m = int(dot_samples or 32)
        self.dot_samples = m
        self.detector_shape = (self.n_subap, self.n_subap)
        self.pupil_origins = np.array([[0, 0]])

        d = self.dot_diameter_lod
        x = (np.arange(n) - (n - 1) / 2) / n           # pupil coordinate [D]
        u = (np.arange(m) - (m - 1) / 2) * (d / m)     # focal coordinate [lambda/D]
        A = np.exp(-2j * np.pi * np.outer(u, x)) / n   # (m, n): E -> F[E] (dx = 1/n)
        B = np.exp(2j * np.pi * np.outer(x, u)) * (d / m)  # (n, m): inverse, du = d/m
        W = _dot_weights(m) * (1 - np.exp(1j * self.phase_shift_rad))
        self._A = A.astype(np.complex64)
        self._AT = np.ascontiguousarray(A.T).astype(np.complex64)
        self._B = B.astype(np.complex64)
        self._BT = np.ascontiguousarray(B.T).astype(np.complex64)
        self._W = W.astype(np.complex64)
        self._t = t = self._transmission
        self._t32 = t.astype(np.float32)      # the field's amplitude (float32: complex64 products)
        self._field = np.zeros((n, n), dtype=np.complex64)
        self._init_signals(valid_threshold)

    def dot_filtered(self, opd_m: np.ndarray) -> np.ndarray:
        """``b`` = the pupil-plane field of the light inside the dot, (n_px, n_px) complex64."""
        opd = self._check_opd(opd_m)
        e = np.empty((self.n_px, self.n_px), dtype=np.complex64)
        pupil_field(self._t32, opd, 2 * math.pi / self.wavelength_m, e)
        c = (self._A @ e @ self._AT) * self._W
        return self._B @ c @ self._BT / np.complex64(1 - np.exp(1j * self.phase_shift_rad))

    def image(self, opd_m: np.ndarray, windows_only: bool = False) -> np.ndarray:
        """Noiseless detector frame (float32, (n_subap, n_subap)), fraction of photons per pixel.

        ``windows_only`` changes nothing here: the detector is the single pupil image."""
        opd = self._check_opd(opd_m)
        e = self._field
        pupil_field(self._t32, opd, 2 * math.pi / self.wavelength_m, e)
        c = self._A @ e                 # (m, n)
        c = c @ self._AT                # (m, m): focal field on the dot grid
        c *= self._W                    # dot weights x (1 - e^{i theta})
        c = self._B @ c                 # (n, m)
        e_out = e - c @ self._BT        # (n, n)
        out = np.zeros(self.detector_shape, dtype=np.float32)
        _accumulate_abs2_binned(e_out, self.bin, 1.0 / self._flux, out)
        return out


def clear_pupil_b0(r_over_d: np.ndarray, dot_diameter_lod: float, n_quad: int = 400) -> np.ndarray:
    """Analytic dot-filtered field ``b0(r)`` of a clear circular pupil of unit amplitude.

    ``b0(r) = int_0^{d/2} pi J1(pi u) J0(2 pi u r/D) du`` (Hankel transform of the Airy
    amplitude ``(pi/4) 2 J1(pi u)/(pi u)`` over the dot, u in lambda/D); ``b0(0) = 1 - J0(pi d/2)``.
    Gauss-Legendre quadrature, independent of the MFT used by :class:`ZernikeWFS`.
    """
    g, w = np.polynomial.legendre.leggauss(n_quad)
    half = dot_diameter_lod / 2
    u = (g + 1) * half / 2
    w = w * half / 2
    r = np.asarray(r_over_d, dtype=float)[..., None]
    return np.sum(w * np.pi * j1(np.pi * u) * j0(2 * np.pi * u * r), axis=-1)

