"""Spatial power spectral density of a pupil-plane OPD (the end-to-end residual's PSD).

The estimate is pre-whitened: the periodograms of the OPD's first differences along x and
along y, each windowed by a smooth taper ``w`` (``min`` of the two pixels'), mean removed,
zero-padded ``pad`` times, summed and divided by the differences' response
``|H|^2 = 4 (sin^2(pi kx dx) + sin^2(pi ky dx))``:

    P(k) = sum_a |sum_x w_a d_a(x) e^{-2 pi i k.x} dx^2|^2 / (sum_x w_a^2 dx^2) / |H(k)|^2
                                                                   [m^2 / (cycles/m)^2].

The taper is 1 out to 0.7 of the pupil radius and falls as cos^2 to 0 at the edge, times a
sin^2 rise from 0 at the central obstruction's radius to 1 at twice it (the OPD behind the
obstruction is not sensed); the spiders' thin shadows are kept (the DMs are continuous there).

Why both: a hard-edged window (the pupil's transmission) has a ~k^-3 spectral tail. On an
open-loop screen (k^-11/3) it leaks the low-frequency power into every frequency (1.8x at
2-4, 3.7x at 16-20 cycles per pupil); pre-whitening flattens the spectrum, but with a hard
edge it then leaks a closed-loop residual's fitting power (beyond the control radius) into
the corrected band (30-100x). With the smooth taper and pre-whitening, on FFT screens of
known PSD: open loop within 7 % from 2 to 40 cycles per pupil (0.73 in 1-2, the taper's
spectral resolution), a fitting-only "closed-loop" spectrum within 12-20 % from 2 to 16
cycles (2.4x in 1-2; docs/findings/psf-psd.md).

:meth:`SpatialPsd.expected` is the exact mean of the estimate for a field of given structure
function (its window included): 0.787 of von Karman at 1-2 cycles per pupil, within 4 % of it
from 2 to 20.

With ``pad = 2`` the frequency grid is the Fourier model's (:class:`ristretto_grid.fourier.
psd.FrequencyGrid`: ``n = 2 n_px``, ``dk = 1 / (2 D)``, zero frequency at ``n // 2``), so the
two compare pixel by pixel.
"""
from __future__ import annotations

from typing import Any, Callable, Optional, Tuple

import numpy as np

from .pupil import VLT_OBSTRUCTION_M


def psd_window(pupil: Any, obstruction_m: float = VLT_OBSTRUCTION_M, flat_fraction: float = 0.7) -> np.ndarray:
    """(N,) taper of the estimate (module docstring)."""
    r = np.hypot(np.asarray(pupil.grid.x), np.asarray(pupil.grid.y)) / (0.5 * float(pupil.diameter_m))
    a = float(flat_fraction)
    edge = np.where(r < a, 1.0, np.where(r < 1.0, np.cos(0.5 * np.pi * (r - a) / (1.0 - a)) ** 2, 0.0))
    ro = obstruction_m / float(pupil.diameter_m)
    rise = np.where(r < ro, 0.0, np.where(r < 2 * ro, np.sin(0.5 * np.pi * (r - ro) / ro) ** 2, 1.0))
    return edge * rise


class SpatialPsd:
    """Pre-whitened periodogram of OPD maps on ``pupil`` (module docstring); :meth:`add`
    accumulates, :attr:`mean_psd` is the centred 2-D mean, :func:`azimuthal_average` its profile."""

    def __init__(self, pupil: Any, pad: int = 2):
        n = int(pupil.n_px)
        self.n_px, self.pad = n, int(pad)
        self.n = self.pad * n
        self.diameter_m = float(pupil.diameter_m)
        self.dx = self.diameter_m / n
        self.dk = 1.0 / (self.n * self.dx)                     # [cycles/m]
        t = psd_window(pupil).reshape(n, n)
        self.w = (np.minimum(t[:-1, :], t[1:, :]), np.minimum(t[:, :-1], t[:, 1:]))   # windows of d/dy, d/dx
        self.w_mean = tuple(w / np.sum(w) for w in self.w)
        self.norm = tuple(self.dx ** 2 / np.sum(w ** 2) for w in self.w)
        k1 = (np.arange(self.n) - self.n // 2) * self.dk
        h = 4.0 * (np.sin(np.pi * k1[None, :] * self.dx) ** 2 + np.sin(np.pi * k1[:, None] * self.dx) ** 2)
        h[self.n // 2, self.n // 2] = np.inf                   # no estimate at k = 0
        self.inv_h = 1.0 / h
        self._buf = np.zeros((self.n, self.n))
        self._acc = np.zeros((self.n, self.n))
        self.count = 0

    def periodogram(self, opd_m: np.ndarray) -> np.ndarray:
        """(n, n) PSD estimate of one OPD map (N,) [m], centred (zero frequency at ``n // 2``)."""
        o = np.asarray(opd_m, dtype=np.float64).reshape(self.n_px, self.n_px)
        out = np.zeros((self.n, self.n))
        for axis, w, wm, norm in zip((0, 1), self.w, self.w_mean, self.norm):
            d = np.diff(o, axis=axis)
            self._buf[:] = 0.0
            self._buf[: d.shape[0], : d.shape[1]] = (d - np.sum(wm * d)) * w
            f = np.fft.fft2(self._buf)
            out += (f.real ** 2 + f.imag ** 2) * norm
        return np.fft.fftshift(out) * self.inv_h

    def add(self, opd_m: np.ndarray) -> None:
        self._acc += self.periodogram(opd_m)
        self.count += 1

    @property
    def mean_psd(self) -> np.ndarray:
        """(n, n) mean PSD over the maps added, centred."""
        return self._acc / max(self.count, 1)

    def expected(self, structure_function_m2: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
        """(n, n) exact mean of :meth:`periodogram` over a Gaussian field of stationary increments
        with OPD structure function ``D(ry, rx)`` [m^2] (separations in m), centred.

        The first differences ``d`` along an axis of unit step ``e`` have the covariance
        ``C(l) = (D(l + e) + D(l - e)) / 2 - D(l)``; the windowed, mean-removed ``y = w (d - mu)``,
        ``mu = sum(w_mean d)``, has ``E|Y(k)|^2 = FT[R_w C](k) - 2 Re(conj(W(k)) FT[w (C * w_mean)](k))
        + |W(k)|^2 sum(w_mean (C * w_mean))``, ``R_w`` the window's autocorrelation: so the
        estimator's window, pre-whitening and mean removal are all in it (the expected
        periodogram), and a measured estimate compares with it free of the estimator's bias.
        """
        n, npx, dx = self.n, self.n_px, self.dx
        lag = np.arange(n)
        lag = np.where(lag < n // 2, lag, lag - n) * dx            # circular lags [m] (n >= 2 n_px - 1)
        ly, lx = np.meshgrid(lag, lag, indexing="ij")
        out = np.zeros((n, n))
        for (ey, ex), w, wm, norm in zip(((dx, 0.0), (0.0, dx)), self.w, self.w_mean, self.norm):
            c = 0.5 * (structure_function_m2(ly + ey, lx + ex) + structure_function_m2(ly - ey, lx - ex)) \
                - structure_function_m2(ly, lx)
            fc = np.fft.fft2(c)
            u = np.zeros((n, n))
            u[: w.shape[0], : w.shape[1]] = w
            v = np.zeros((n, n))
            v[: wm.shape[0], : wm.shape[1]] = wm
            fu = np.fft.fft2(u)
            cw = np.real(np.fft.ifft2(fc * np.fft.fft2(v)))          # (C * w_mean)(x)
            a2 = np.real(np.fft.fft2(np.real(np.fft.ifft2(np.abs(fu) ** 2)) * c))
            cross = np.real(np.conj(fu) * np.fft.fft2(u * cw))
            mu2 = float(np.sum(v * cw))
            out += (a2 - 2.0 * cross + np.abs(fu) ** 2 * mu2) * norm
        return np.fft.fftshift(out) * self.inv_h

    def k_cycles_per_pupil(self) -> np.ndarray:
        """(n, n) |k| of the centred grid [cycles per pupil]."""
        k1 = (np.arange(self.n) - self.n // 2) * self.dk * self.diameter_m
        return np.hypot(k1[None, :], k1[:, None])


def azimuthal_average(psd_2d: np.ndarray, k_cycles_per_pupil: np.ndarray, step: float = 0.5,
                      k_max: Optional[float] = None) -> Tuple[np.ndarray, np.ndarray]:
    """(bin centres [cycles per pupil], mean of ``psd_2d`` in each annulus): annuli of ``step``
    centred on multiples of it, out to ``k_max`` (default: the grid's Nyquist radius); the
    first bin (a disc around k = 0, where the estimate is 0) is NaN."""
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
        prof = s / cnt
    prof[0] = np.nan
    return centres, prof
