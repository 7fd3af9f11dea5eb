"""WFS detector: photon noise, avalanche excess noise and read noise (SPEC section 3).

Photon budget per frame: ``N = flux_photons_per_ms * 1e3 * frame_time_s * duty_cycle``
(the flux includes all transmissions; the duty cycle is the fraction of the frame spent
integrating). A noiseless image ``img`` (fraction of the photons per pixel, sum ~1) is read
as follows, per pixel ``i`` with ``lam_i = N img_i`` expected photo-electrons:

1. photon noise: ``k_i ~ Poisson(lam_i)`` (inversion of the CDF below a mean of 25 - the
   few photo-electrons per pixel of a fast loop - numpy's sampler above);
2. excess noise of the avalanche gain (e-APD / EMCCD), variance multiplied by ``F``:
   ``excess_model="gamma"``: the gain of each photo-electron is gamma
   distributed with mean 1 and variance ``F - 1``, so ``k`` electrons give
   ``e_i ~ Gamma(shape=k_i / (F - 1), scale=F - 1)`` (mean ``k_i``, variance ``(F-1) k_i``;
   ``F = 2`` is the high-gain EMCCD law); total variance ``F lam_i``.
   ``excess_model="scaled_poisson"`` (the default of ``DetectorConfig``): ``e_i = F * Poisson(lam_i / F)`` (same mean and
   variance, quantised in steps of ``F``);
3. read noise: ``+ Normal(0, read_noise_e)`` electrons referred to the input (after the gain),
   drawn in float32;
4. the result is divided by ``N``, so it is again a fraction of the photons (sum ~1) and
   :meth:`IntensityWFS.signal` reads noiseless and noisy frames alike.

``enabled=False`` returns the input image unchanged (the same object). All randomness comes
from the ``numpy.random.Generator`` passed in. ``pixels`` (flat indices, e.g. a sensor's
``valid_index``) restricts the reading to those pixels - the others come out 0 - which
gives the same signal for a fraction of the cost, the pixel noises being independent.
"""
from __future__ import annotations

from typing import Optional

import numba
import numpy as np

from ..config import DetectorConfig as _DetectorConfig

_DEFAULTS = _DetectorConfig()

#: below this mean the Poisson draw is done by inversion in compiled code (see _poisson_small)
_INVERSION_MAX_MEAN = 25.0


_RECIP = 1.0 / np.arange(1, 4097, dtype=np.float64)    # 1/k for the CDF recursion


@numba.njit(cache=True)
def _poisson_small(lam, emlam, u, recip, k_out):  # pragma: no cover - compiled
    """Poisson draws by inversion of the CDF (sequential search), one uniform each.

    ``k_out[i] = min{k : F(k; lam[i]) >= u[i]}`` with ``emlam = exp(-lam)`` and
    ``recip[k] = 1 / (k + 1)``. Exact for a uniform ``u`` (the CDF is summed in float64; the
    search stops once the terms fall below 1e-17 of the sum, where rounding would decide).
    Entries with ``lam[i] >= 25`` are left as -1 for the caller (numpy's PTRS sampler).
    Cheaper than numpy's per-pixel sampler at the loop's few photo-electrons per pixel
    (docs/findings/loop-config.md).
    """
    for i in range(lam.size):
        m = lam[i]
        if m >= _INVERSION_MAX_MEAN:
            k_out[i] = -1
            continue
        if m <= 0.0:
            k_out[i] = 0
            continue
        p = emlam[i]                # exp(-m), vectorised by the caller
        c = p
        k = 0
        ui = u[i]
        while ui > c and k < 4095:
            p *= m * recip[k]       # p_k = p_{k-1} m / k
            k += 1
            c += p
            if p < 1e-17 * c and k > m:
                break
        k_out[i] = k


@numba.njit(cache=True)
def _scaled_means(img, pixels, n_photons, f_div, lam_out):  # pragma: no cover - compiled
    """lam_out[i] = max(float64(img[pixels[i]]) * n_photons, 0) / f_div as numpy computes it
    (the product, the clip at 0 with NaN kept, then the division; ``f_div = 0``: none)."""
    for i in range(pixels.size):
        v = np.float64(img[pixels[i]]) * n_photons
        if v < 0.0:
            v = 0.0
        if f_div != 0.0:
            v = v / f_div
        lam_out[i] = v


@numba.njit(cache=True)
def _finish_read(k, f, noise, read_noise, inv_n, pixels, out):  # pragma: no cover - compiled
    """out[pixels[i]] = (float32(f * k[i]) + read_noise * noise[i]) * inv_n in float32, the
    operations (and roundings) of the numpy path; ``f = 0``: no excess factor; ``noise`` empty:
    no read noise."""
    has_noise = noise.size > 0
    for i in range(pixels.size):
        kf = np.float64(k[i])
        if f != 0.0:
            kf = f * kf
        e = np.float32(kf)
        if has_noise:
            e = e + read_noise * noise[i]
        out[pixels[i]] = e * inv_n


class Detector:
    """Noisy read-out of a WFS image normalised to the photon count.

    Parameters
    ----------
    flux_photons_per_ms : float
        photons per millisecond reaching the detector [ph/ms].
    frame_time_s : float
        frame period [s] (1 / loop rate).
    duty_cycle : float
        integrating fraction of the frame, in (0, 1].
    excess_noise_factor : float
        ``F`` >= 1, variance multiplier of the avalanche gain.
    read_noise_e : float
        read noise [e- RMS] referred to the input.
    rng : numpy.random.Generator
        source of all randomness (required when enabled).
    enabled : bool
        False: :meth:`read` returns its input unchanged.
    pixels : array of int or None
        flat indices of the pixels to read (None: all).
    excess_model : str
        "gamma" or "scaled_poisson" (see the module docstring). Defaults: the schema's
        (:class:`ristretto_grid.config.DetectorConfig`).
    """

    def __init__(self, flux_photons_per_ms: float, frame_time_s: float,
                 duty_cycle: float = _DEFAULTS.duty_cycle,
                 excess_noise_factor: float = _DEFAULTS.excess_noise_factor,
                 read_noise_e: float = _DEFAULTS.read_noise_e,
                 rng: Optional[np.random.Generator] = None, enabled: bool = True,
                 pixels: Optional[np.ndarray] = None, excess_model: str = _DEFAULTS.excess_model):
        if flux_photons_per_ms <= 0 or frame_time_s <= 0:
            raise ValueError("flux_photons_per_ms and frame_time_s must be > 0")
        if not 0 < duty_cycle <= 1:
            raise ValueError(f"duty_cycle={duty_cycle}: must be in (0, 1]")
        if excess_noise_factor < 1:
            raise ValueError(f"excess_noise_factor={excess_noise_factor}: must be >= 1")
        if read_noise_e < 0:
            raise ValueError(f"read_noise_e={read_noise_e}: must be >= 0")
        if excess_model not in ("gamma", "scaled_poisson"):
            raise ValueError(f"excess_model={excess_model!r}: gamma | scaled_poisson")
        if enabled and rng is None:
            raise ValueError("an enabled Detector needs a numpy.random.Generator (rng=...)")
        self.flux_photons_per_ms = float(flux_photons_per_ms)
        self.frame_time_s = float(frame_time_s)
        self.duty_cycle = float(duty_cycle)
        self.excess_noise_factor = float(excess_noise_factor)
        self.read_noise_e = float(read_noise_e)
        self.rng = rng
        self.enabled = bool(enabled)
        self.excess_model = excess_model
        self.pixels = None if pixels is None else np.asarray(pixels, dtype=np.intp)

    @classmethod
    def from_config(cls, det_cfg, frame_time_s: float, rng: Optional[np.random.Generator],
                    enabled: bool = True, pixels: Optional[np.ndarray] = None) -> "Detector":
        """From a :class:`ristretto_grid.config.DetectorConfig` (every field read, no fallback)."""
        return cls(det_cfg.flux_photons_per_ms, frame_time_s, duty_cycle=det_cfg.duty_cycle,
                   excess_noise_factor=det_cfg.excess_noise_factor, read_noise_e=det_cfg.read_noise_e,
                   rng=rng, enabled=enabled, pixels=pixels, excess_model=det_cfg.excess_model)

    @property
    def n_photons(self) -> float:
        """Expected photons per frame: flux x frame time x duty cycle."""
        return self.flux_photons_per_ms * 1e3 * self.frame_time_s * self.duty_cycle

    def _poisson(self, lam: np.ndarray) -> np.ndarray:
        """Poisson counts (float64) of means ``lam``: inversion below a mean of 25, numpy above."""
        lam = np.ascontiguousarray(lam, dtype=np.float64)
        u = self.rng.random(lam.size)
        k = np.empty(lam.size, dtype=np.int64)
        flat = lam.ravel()
        _poisson_small(flat, np.exp(-flat), u, _RECIP, k)
        big = k < 0
        if big.any():
            k[big] = self.rng.poisson(flat[big])
        return k.astype(np.float64).reshape(lam.shape)

    def read(self, img: np.ndarray) -> np.ndarray:
        """Noisy frame normalised by the expected photon count (float32, shape of ``img``)."""
        if not self.enabled:
            return img
        F = self.excess_noise_factor
        if (self.pixels is not None and (F == 1.0 or self.excess_model == "scaled_poisson")
                and isinstance(img, np.ndarray) and img.dtype == np.float32):
            return self._read_fused(img, F)
        n = self.n_photons
        flat = np.ravel(img)
        lam = flat if self.pixels is None else flat[self.pixels]
        lam = np.maximum(lam.astype(np.float64) * n, 0.0)
        rng = self.rng
        F = self.excess_noise_factor
        if F > 1.0:
            if self.excess_model == "gamma":
                k = self._poisson(lam)
                e = rng.gamma(k / (F - 1.0), F - 1.0)
            else:
                e = F * self._poisson(lam / F)
        else:
            e = self._poisson(lam)
        e = e.astype(np.float32)
        if self.read_noise_e > 0:
            e += np.float32(self.read_noise_e) * rng.standard_normal(e.shape, dtype=np.float32)
        e *= np.float32(1.0 / n)
        if self.pixels is None:
            return e.reshape(np.shape(img))
        out = np.zeros(np.size(img), dtype=np.float32)
        out[self.pixels] = e
        return out.reshape(np.shape(img))

    def _read_fused(self, img: np.ndarray, F: float) -> np.ndarray:
        """:meth:`read` of a float32 image on ``pixels`` without excess noise or with the
        ``scaled_poisson`` model, in two compiled passes around the same random draws (same
        generator calls, in the same order, same float roundings: bit-identical to the numpy
        path, ``tests/test_wfs.py``)."""
        n = self.n_photons
        flat = np.ravel(img)
        m = self.pixels.size
        lam = np.empty(m)
        _scaled_means(flat, self.pixels, n, F if F > 1.0 else 0.0, lam)
        k = self._poisson_counts(lam)
        rng = self.rng
        noise = (rng.standard_normal(m, dtype=np.float32) if self.read_noise_e > 0
                 else np.empty(0, dtype=np.float32))
        out = np.zeros(flat.size, dtype=np.float32)
        _finish_read(k, F if F > 1.0 else 0.0, noise, np.float32(self.read_noise_e),
                     np.float32(1.0 / n), self.pixels, out)
        return out.reshape(img.shape)

    def _poisson_counts(self, lam: np.ndarray) -> np.ndarray:
        """:meth:`_poisson` as int64 counts (``lam`` float64, contiguous, 1-D)."""
        u = self.rng.random(lam.size)
        k = np.empty(lam.size, dtype=np.int64)
        _poisson_small(lam, np.exp(-lam), u, _RECIP, k)
        big = k < 0
        if big.any():
            k[big] = self.rng.poisson(lam[big])
        return k
