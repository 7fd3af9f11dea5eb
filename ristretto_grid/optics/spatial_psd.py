"""Spatial power spectral density of a pupil-plane OPD (the end-to-end residual's PSD).

The estimate is the periodogram of the OPD windowed by a smooth taper ``w`` (piston removed
with the same weights), zero-padded ``pad`` times:

    P(k) = |sum_x w(x) opd(x) e^{-2 pi i k.x} dx^2|^2 / (sum_x w(x)^2 dx^2)      [m^2 / (cycles/m)^2],

so that ``sum_k P(k) dk^2`` is the pupil-weighted mean square of the OPD (Parseval). With
``pad = 2`` the frequency grid is the Fourier model's (:class:`ristretto_grid.fourier.psd.
FrequencyGrid`: ``n = 2 n_px``, ``dk = 1 / (2 D)``, zero frequency at ``n // 2``), so the
two compare pixel by pixel.

Why a taper and not the pupil's transmission: the hard edge of the pupil leaks the strong
low-frequency power (tip, tilt, focus) into every frequency through the edge's |FT|^2 tail
(~k^-3, shallower than the turbulence's k^-11/3): on an open-loop screen the transmission
window overestimates the PSD 1.5x at 2 and 4x at 20 cycles per pupil. The taper is
``(1 - r^2)^2`` on the disc of diameter D (r in units of the pupil radius), times a smooth
(sin^2) rise from 0 at the central obstruction's radius to 1 at twice it, so that the
unsensed OPD behind the obstruction does not enter; the spiders' thin shadows are kept (the
DMs are continuous there). The taper's spectral width (~2 cycles per pupil) smooths the
estimate below ~2 cycles per pupil (docs/findings/psf-psd.md).
"""
from __future__ import annotations

from typing import Any, Tuple

import numpy as np

from .pupil import VLT_OBSTRUCTION_M


def psd_window(pupil: Any, obstruction_m: float = VLT_OBSTRUCTION_M) -> np.ndarray:
    """(N,) taper of the estimate (module docstring)."""
    r = np.hypot(np.asarray(pupil.grid.x), np.asarray(pupil.grid.y)) / (0.5 * float(pupil.diameter_m))
    ro = obstruction_m / float(pupil.diameter_m)
    rise = np.where(r < ro, 0.0, np.where(r < 2 * ro, np.sin(0.5 * np.pi * (r - ro) / ro) ** 2, 1.0))
    return np.clip(1.0 - r * r, 0.0, None) ** 2 * rise


class SpatialPsd:
    """Periodogram of OPD maps on ``pupil`` (module docstring); :meth:`add` accumulates, the
    2-D mean is :attr:`mean_psd`, its azimuthal average :meth:`azimuthal`."""

    def __init__(self, pupil: Any, pad: int = 2):
        n = int(pupil.n_px)
        self.n_px, self.pad = n, int(pad)
        self.n = self.pad * n
        self.diameter_m = float(pupil.diameter_m)
        self.dx = self.diameter_m / n
        self.dk = 1.0 / (self.n * self.dx)                     # [cycles/m]
        self.w = psd_window(pupil)
        self.w_mean = self.w / np.sum(self.w)
        self.norm = self.dx ** 4 / (np.sum(self.w ** 2) * self.dx ** 2)
        self._buf = np.zeros((self.n, self.n))
        self._acc = np.zeros((self.n, self.n))
        self.count = 0

    def periodogram(self, opd_m: np.ndarray) -> np.ndarray:
        """(n, n) periodogram of one OPD map (N,) [m], centred (zero frequency at ``n // 2``)."""
        o = np.asarray(opd_m, dtype=np.float64)
        n = self.n_px
        self._buf[:n, :n] = ((o - self.w_mean @ o) * self.w).reshape(n, n)
        f = np.fft.fftshift(np.fft.fft2(self._buf))
        return (f.real ** 2 + f.imag ** 2) * self.norm

    def add(self, opd_m: np.ndarray) -> None:
        self._acc += self.periodogram(opd_m)
        self.count += 1

    @property
    def mean_psd(self) -> np.ndarray:
        """(n, n) mean PSD over the maps added, centred."""
        return self._acc / max(self.count, 1)

    def k_cycles_per_pupil(self) -> np.ndarray:
        """(n, n) |k| of the centred grid [cycles per pupil]."""
        k1 = (np.arange(self.n) - self.n // 2) * self.dk * self.diameter_m
        return np.hypot(k1[None, :], k1[:, None])


def azimuthal_average(psd_2d: np.ndarray, k_cycles_per_pupil: np.ndarray, step: float = 0.5,
                      k_max: float = None) -> Tuple[np.ndarray, np.ndarray]:
    """(bin centres [cycles per pupil], mean of ``psd_2d`` in each annulus): annuli of ``step``
    centred on multiples of it, out to ``k_max`` (default: the grid's Nyquist radius)."""
    k = np.asarray(k_cycles_per_pupil)
    if k_max is None:
        k_max = float(np.max(np.abs(k[k.shape[0] // 2])))
    n_bins = int(np.floor(k_max / step + 0.5))
    centres = np.arange(n_bins) * step
    idx = np.floor(k / step + 0.5).astype(np.int64).reshape(-1)
    keep = idx < n_bins
    cnt = np.bincount(idx[keep], minlength=n_bins).astype(float)
    s = np.bincount(idx[keep], weights=np.asarray(psd_2d, dtype=float).reshape(-1)[keep], minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        return centres, s / cnt
