"""The science focal plane: PSF and perfect-coronagraph PSF at every science wavelength.

One angular grid serves every wavelength, fixed in angle like the fibers: square pixels of
``pixel_lod0`` lambda0/D (lambda0 = 730 nm), an odd number across so that a pixel sits on the
star, out to ``half_width_lod0`` lambda0/D. The default (0.4 lambda0/D, +-34.8 lambda0/D,
175 px) is Nyquist-sampled at 620 nm (0.425 lambda0/D) and reaches 30.2 lambda/D at 840 nm,
past the 41-actuator HODM's control radius (20 lambda/D).

The perfect coronagraph (Cavarroc et al. 2006; Sivaramakrishnan & Lloyd 2005) removes from
each frame's pupil field E = A exp(i phi) its projection on the unaberrated field A,
E_c = E - <E, A> / <A, A> A, so that a flat wavefront (any piston) leaves nothing. By
linearity its image is F(E) - c F(A), with F(A) computed once per wavelength: one transform
per wavelength gives both images.

:meth:`FocalPlane.images` uses hcipy's :class:`~hcipy.MatrixFourierTransform` (the reference);
:meth:`FocalPlane.images_fast` (the loop's) is the same transform in its separable form, two
complex64 matrix products per wavelength. Both normalise each wavelength's images to the peak
of its own unaberrated PSF.
"""
from __future__ import annotations

from typing import Any, Sequence, Tuple

import hcipy
import numpy as np


#: Reference wavelength of the angular axes [m] (the PIAAN's lambda0).
LAMBDA0_M = 730e-9
#: Default pixel [lambda0/D] and half width [lambda0/D] of the science focal grid.
PIXEL_LOD0 = 0.4
HALF_WIDTH_LOD0 = 34.8
RAD_TO_MAS = 180.0 / np.pi * 3600e3


class FocalPlane:
    """PSF and perfect-coronagraph PSF of the residual phase at ``wavelengths_m`` on one
    angular grid (module docstring); images normalised to each wavelength's unaberrated peak."""

    def __init__(self, pupil: Any, wavelengths_m: Sequence[float], lambda0_m: float = LAMBDA0_M,
                 pixel_lod0: float = PIXEL_LOD0, half_width_lod0: float = HALF_WIDTH_LOD0):
        if pixel_lod0 <= 0 or half_width_lod0 < pixel_lod0:
            raise ValueError(f"focal grid: pixel {pixel_lod0} and half width {half_width_lod0} lambda0/D must be > 0")
        self.pupil = pupil
        self.wavelengths_m = tuple(float(w) for w in wavelengths_m)
        self.lambda0_m = float(lambda0_m)
        D = float(pupil.diameter_m)
        self.n_focal = 2 * int(round(half_width_lod0 / pixel_lod0)) + 1
        self.pixel_lod0 = float(pixel_lod0)
        self.axis_lod0 = (np.arange(self.n_focal) - self.n_focal // 2) * self.pixel_lod0     # [lambda0/D]
        self.axis_rad = self.axis_lod0 * self.lambda0_m / D
        self.axis_mas = self.axis_rad * RAD_TO_MAS
        self.shape = (self.n_focal, self.n_focal)
        n = pupil.n_px
        step = self.pixel_lod0 * self.lambda0_m / D
        self.grid = hcipy.make_uniform_grid(self.shape, [self.n_focal * step] * 2)   # [rad]
        self._amp = np.asarray(pupil.transmission, dtype=np.float64)
        self._a2 = float(np.sum(self._amp ** 2))
        self._t32 = np.asarray(pupil.transmission, dtype=np.float32)
        self._t32_2d = self._t32.reshape(n, n)
        self._t_norm = self._amp / self._a2                                  # projection weights A / <A, A>
        xp = np.asarray(pupil.grid.x).reshape(n, n)[0]                       # pupil x [m] (= y)
        self._mft, self._ax, self._ax_t, self._f0, self._peak, self._f0_fast, self._peak_fast = ([] for _ in range(7))
        for lam in self.wavelengths_m:
            mft = hcipy.MatrixFourierTransform(pupil.grid, self.grid.scaled(2 * np.pi / lam))
            f0 = np.asarray(mft.forward(hcipy.Field(self._amp.astype(np.complex128), pupil.grid)))
            self._mft.append(mft)
            self._f0.append(f0)
            self._peak.append(float(np.max(np.abs(f0) ** 2)))
            ang = np.exp(-2j * np.pi * np.outer(self.axis_rad, xp) / lam)       # (n_focal, n)
            ax = np.ascontiguousarray(ang, dtype=np.complex64)
            ax_t = np.ascontiguousarray(ang.T, dtype=np.complex64)
            f0f = ax @ self._t32_2d.astype(np.complex64) @ ax_t
            self._ax.append(ax)
            self._ax_t.append(ax_t)
            self._f0_fast.append(f0f)
            self._peak_fast.append(float(np.max(f0f.real ** 2 + f0f.imag ** 2)))
        self._e = np.empty((n, n), dtype=np.complex64)

    @property
    def n_wavelengths(self) -> int:
        return len(self.wavelengths_m)

    def separation_lod0(self) -> np.ndarray:
        """(n_focal, n_focal) distance of each pixel from the star [lambda0/D]."""
        return np.hypot(self.axis_lod0[:, None], self.axis_lod0[None, :])

    def images(self, i: int, phase_rad: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(PSF, coronagraphic PSF) at wavelength ``i`` of the pupil phase ``phase_rad`` (N,)
        through hcipy's MatrixFourierTransform, float64, normalised to the unaberrated peak."""
        e = self._amp * np.exp(1j * np.asarray(phase_rad, dtype=np.float64))
        c = np.sum(self._amp * e) / self._a2
        f = np.asarray(self._mft[i].forward(hcipy.Field(e, self.pupil.grid)))
        fc = f - c * self._f0[i]
        return ((np.abs(f) ** 2 / self._peak[i]).reshape(self.shape),
                (np.abs(fc) ** 2 / self._peak[i]).reshape(self.shape))

    def images_fast(self, i: int, phase_rad: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """:meth:`images` as two complex64 matrix products (float32 images)."""
        e = self._e
        ph = np.asarray(phase_rad, dtype=np.float32).reshape(e.shape)    # float32 like the sensors' fields
        np.multiply(np.cos(ph) + 1j * np.sin(ph), self._t32_2d, out=e)
        ef = e.reshape(-1)
        c = np.complex64(complex(self._t_norm @ ef.real, self._t_norm @ ef.imag))   # <E, A> / <A, A>, float64
        f = self._ax[i] @ e @ self._ax_t[i]
        peak = np.float32(self._peak_fast[i])
        psf = (f.real ** 2 + f.imag ** 2) / peak
        f -= c * self._f0_fast[i]
        return psf, (f.real ** 2 + f.imag ** 2) / peak


def radial_bins(sep_lod0: np.ndarray, width_lod0: float, max_lod0: float) -> Tuple[np.ndarray, np.ndarray]:
    """(centres [lambda0/D], bin index of every pixel, -1 outside) of annuli of ``width_lod0``
    centred on multiples of the width (the first a disc of radius width / 2), out to ``max_lod0``."""
    n_bins = int(np.floor(max_lod0 / width_lod0 + 0.5))
    centres = np.arange(n_bins) * width_lod0
    idx = np.floor(sep_lod0 / width_lod0 + 0.5).astype(np.int64)
    idx[idx >= n_bins] = -1
    return centres, idx


def azimuthal_profile(image: np.ndarray, bin_index: np.ndarray, n_bins: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Azimuthal (mean, standard deviation, maximum) of ``image`` in each annulus of
    :func:`radial_bins` (NaN in an empty one)."""
    img = np.asarray(image, dtype=np.float64).reshape(-1)
    idx = bin_index.reshape(-1)
    keep = idx >= 0
    idx, img = idx[keep], img[keep]
    cnt = np.bincount(idx, minlength=n_bins).astype(np.float64)
    s1 = np.bincount(idx, weights=img, minlength=n_bins)
    s2 = np.bincount(idx, weights=img * img, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s1 / cnt
        std = np.sqrt(np.maximum(s2 / cnt - mean * mean, 0.0))
    mx = np.full(n_bins, -np.inf)
    np.maximum.at(mx, idx, img)
    mx[cnt == 0] = np.nan
    return mean, std, mx
