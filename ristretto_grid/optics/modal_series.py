"""The common machinery of the disturbances besides turbulence (SPEC section 5).

:class:`Disturbance` is the interface the frame loop calls (module docstring of
:mod:`ristretto_grid.optics.disturbances`); :class:`ModalSeries` is an OPD ``sum_i a_i(t) B_i``
from a basis ``B`` (k, n_px**2) and coefficient samples ``a`` (n_t, k) on a uniform time grid of
step ``dt_s`` starting at t = 0; between samples the coefficients are interpolated linearly
(exact at the samples, i.e. at the loop's frame times when ``dt_s`` is the frame). Asking past
the generated span (``duration_s`` + a few frames) raises :class:`ValueError` rather than
inventing values. The models (:mod:`.lwe`, :mod:`.vibration`) build on it.
"""
from __future__ import annotations

import math
from typing import Optional, Protocol, runtime_checkable

import numpy as np

#: Frames generated past ``duration_s`` (the loop may ask a little past the end).
MARGIN_FRAMES = 8


@runtime_checkable
class Disturbance(Protocol):
    """An achromatic OPD on the pupil as a function of time."""

    def opd_m(self, t_s: float) -> Optional[np.ndarray]:
        """OPD [m] at time ``t_s`` [s], shape (n_px**2,), float32, pupil-grid pixel order; None: nothing.

        The returned array may be an internal buffer reused by the next call: add it, do not keep it.
        """
        ...


def n_samples(duration_s: float, dt_s: float) -> int:
    """Samples of a series covering [0, duration_s] at step dt_s, plus MARGIN_FRAMES."""
    if not duration_s > 0 or not dt_s > 0:
        raise ValueError(f"duration_s={duration_s}, dt_s={dt_s}: both must be > 0 s")
    return int(math.ceil(duration_s / dt_s - 1e-9)) + 1 + MARGIN_FRAMES


class ModalSeries:
    """OPD ``sum_i a_i(t) basis_i`` [m] (see the module docstring).

    Parameters
    ----------
    basis : (k, n_px**2)
        Dimensionless (or per-metre-of-coefficient) OPD shapes; stored float32.
    coefficients_m : (n_t, k) or (k,)
        Coefficient samples [m] at t = j dt_s (j = 0..n_t-1); a 1-D array is a static pattern.
    dt_s : float
        Sample step [s] (ignored for a static pattern).
    name : str
        What it is (for messages and the record).
    """

    def __init__(self, basis: np.ndarray, coefficients_m: np.ndarray, dt_s: float = 0.0, name: str = ""):
        B = np.ascontiguousarray(basis, dtype=np.float32)
        a = np.asarray(coefficients_m, dtype=np.float64)
        if B.ndim != 2:
            raise ValueError(f"{name}: basis must be (k, n_px**2), got shape {B.shape}")
        self.name = name
        self.basis = B
        self.static = a.ndim == 1
        if a.shape[-1] != B.shape[0]:
            raise ValueError(f"{name}: {a.shape[-1]} coefficients for {B.shape[0]} basis maps")
        self.coefficients_m = a
        self.dt_s = float(dt_s)
        self._buf = np.empty(B.shape[1], dtype=np.float32)
        self._a32 = np.empty(B.shape[0], dtype=np.float32)
        if self.static:
            self._static = (a.astype(np.float32) @ B).astype(np.float32)
            self._static.setflags(write=False)
        else:
            if not self.dt_s > 0:
                raise ValueError(f"{name}: dt_s must be > 0 s for a time series")
            self.span_s = (a.shape[0] - 1) * self.dt_s

    def coefficients_at(self, t_s: float) -> np.ndarray:
        """Coefficients [m] at ``t_s`` [s] (linear interpolation between samples)."""
        if self.static:
            return self.coefficients_m
        if t_s < 0 or t_s > self.span_s * (1 + 1e-12):
            raise ValueError(f"{self.name}: t_s={t_s} s outside the generated span [0, {self.span_s:.6g}] s "
                             "(build it with the run's duration)")
        x = t_s / self.dt_s
        j = int(math.floor(x + 1e-9))
        f = x - j
        a = self.coefficients_m
        if f <= 1e-9 or j + 1 >= a.shape[0]:
            return a[min(j, a.shape[0] - 1)]
        return (1.0 - f) * a[j] + f * a[j + 1]

    def opd_m(self, t_s: float) -> Optional[np.ndarray]:
        if self.static:
            return self._static
        self._a32[:] = self.coefficients_at(t_s)
        return np.matmul(self._a32, self.basis, out=self._buf)
