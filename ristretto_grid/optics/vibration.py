"""Vibrations (SPEC section 5): tip/tilt and low-order modal OPD time series drawn from a PSD.

Modes
-----
Noll-indexed Zernike polynomials (hcipy, j >= 2: 2 = tip along x, 3 = tilt along y, 4 = focus, ...)
on the pupil (evaluated on a disc 2 px wider than D so the grey edge pixels are on the polynomial), Gram-Schmidt orthonormalised in Noll order (piston first) with the pupil's inner
product ``<a, b> = sum w a b / sum w`` (w = pupil transmission, as ``optics/modes.py``): unit RMS,
piston-free, mutually orthogonal on the obstructed, spidered pupil. A coefficient ``a_j(t)`` [m] is
the OPD RMS of mode j over the pupil; the OPD is ``sum_j a_j(t) Z_j`` [m].

PSD of a coefficient
--------------------
One-sided PSD [m^2/Hz] of ``a_j``: the sum of the resonance peaks listing mode j plus the tabulated
file PSD when j is in ``psd_file_modes``. A peak (f0 = ``frequency_hz``, zeta = ``damping``,
sigma = ``rms_m``) is white noise through a damped harmonic oscillator, normalised to variance
sigma^2:

    S(f) = sigma^2 (4 zeta f0^3 / pi) / ((f0^2 - f^2)^2 + (2 zeta f0 f)^2),   int_0^inf S df = sigma^2,

maximum at ``f0 sqrt(1 - 2 zeta^2)``; near the peak a Lorentzian of FWHM ~ ``2 zeta f0``. The file
(``psd_file``): two whitespace- or comma-separated columns, frequency [Hz] and one-sided PSD [m^2/Hz],
``#`` comments; linearly interpolated, zero outside its range. :func:`vibration_psd` is this analytic
PSD (for comparing a closed-loop residual with ``|E(f)|^2 S(f)``).

Synthesis
---------
Gaussian random-phase synthesis on a periodic grid of ``M`` samples at the frame step ``dt``:
``a(t_k) = sum_{i=1}^{M/2-1} [A_i cos(2 pi f_i t_k) + B_i sin(2 pi f_i t_k)]``, ``f_i = i / (M dt)``,
``A_i, B_i ~ N(0, S(f_i) df)`` (independent per mode; the mean is zero). ``M`` is a power of 2 at least
the run's frames and fine enough that ``df = 1 / (M dt) <= zeta f0 / 4`` for every peak (each peak is
resolved by >= 8 bins across its FWHM), capped at 2^22; the run uses the first frames of the period.
The variance of a realisation is ``sum_i S(f_i) df`` in expectation (= sigma^2 up to the part of the
PSD above the Nyquist frequency 1 / (2 dt), which is not synthesised), with a realisation scatter
``sqrt(sum_i (S(f_i) df)^2)``.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, List, Optional, Sequence

import hcipy
import numpy as np

from ..config import VibrationConfig
from .modal_series import ModalSeries, n_samples
from .pupil import Pupil

#: Largest synthesis grid (samples).
MAX_SYNTHESIS_SAMPLES = 2 ** 22


def zernike_modes(pupil: Pupil, noll: Sequence[int]) -> np.ndarray:
    """Unit-RMS, piston-free Zernike modes of Noll indices ``noll`` (>= 2) orthonormal on ``pupil``."""
    noll = [int(j) for j in noll]
    if not noll or min(noll) < 2:
        raise ValueError(f"Noll indices {noll}: >= 2 (2 tip, 3 tilt; piston has no effect)")
    jmax = max(noll)
    # polynomials on a disc 2 px wider than the pupil, so the grey edge pixels (centres up to ~0.7 px
    # outside D) get the polynomial's value and not hcipy's 0 outside the disc; Gram-Schmidt renormalises
    d_m = pupil.diameter_m + 2.0 * pupil.pixel_m
    Z = np.asarray(hcipy.make_zernike_basis(jmax, d_m, pupil.grid, starting_mode=1).transformation_matrix,
                   dtype=np.float64).T                                           # (jmax, n_px^2)
    w = np.asarray(pupil.transmission, dtype=np.float64)
    w = w / w.sum()
    out = np.empty_like(Z)
    for i in range(jmax):                                                        # Gram-Schmidt, Noll order
        v = Z[i].copy()
        for k in range(i):
            v -= (w @ (v * out[k])) * out[k]
        out[i] = v / math.sqrt(float(w @ (v * v)))
    return out[[j - 1 for j in noll]]


def peak_psd(f_hz: np.ndarray, frequency_hz: float, damping: float, rms_m: float) -> np.ndarray:
    """One-sided PSD [m^2/Hz] of one resonance peak (module docstring; integral rms_m^2)."""
    f = np.asarray(f_hz, dtype=np.float64)
    f0, z = float(frequency_hz), float(damping)
    return rms_m ** 2 * (4.0 * z * f0 ** 3 / math.pi) / ((f0 * f0 - f * f) ** 2 + (2.0 * z * f0 * f) ** 2)


def load_psd_file(path: str) -> np.ndarray:
    """(n, 2) array of frequency [Hz] and PSD [m^2/Hz] from a text file (module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"vibration.psd_file={path!r}: no such file")
    txt = p.read_text().replace(",", " ")
    rows = [ln.split("#")[0].split() for ln in txt.splitlines()]
    rows = [r for r in rows if r]
    try:
        a = np.array([[float(r[0]), float(r[1])] for r in rows])
    except (ValueError, IndexError) as exc:
        raise ValueError(f"vibration.psd_file={path!r}: needs two numeric columns (Hz, m^2/Hz)") from exc
    if a.shape[0] < 2 or np.any(np.diff(a[:, 0]) <= 0) or np.any(a[:, 1] < 0):
        raise ValueError(f"vibration.psd_file={path!r}: >= 2 rows, increasing frequencies, PSD >= 0")
    return a


def vibration_modes(vib: VibrationConfig) -> List[int]:
    """Noll indices with a non-zero PSD, sorted."""
    js = {int(j) for p in vib.peaks for j in p.modes}
    if vib.psd_file:
        js |= {int(j) for j in vib.psd_file_modes}
    return sorted(js)


def vibration_psd(vib: VibrationConfig, f_hz: np.ndarray, mode: int = 2,
                  table: Optional[np.ndarray] = None) -> np.ndarray:
    """Analytic one-sided PSD [m^2/Hz] of Noll mode ``mode``'s coefficient for a ``vibration`` block."""
    f = np.asarray(f_hz, dtype=np.float64)
    s = np.zeros_like(f)
    for p in vib.peaks:
        if int(mode) in [int(j) for j in p.modes]:
            s = s + peak_psd(f, p.frequency_hz, p.damping, p.rms_m)
    if vib.psd_file and int(mode) in [int(j) for j in vib.psd_file_modes]:
        t = load_psd_file(vib.psd_file) if table is None else table
        s = s + np.interp(f, t[:, 0], t[:, 1], left=0.0, right=0.0)
    return s


def synthesis_length(vib: VibrationConfig, n_frames: int, dt_s: float) -> int:
    """``M`` of the module docstring."""
    df_max = min([0.25 * float(p.damping) * float(p.frequency_hz) for p in vib.peaks] or [np.inf])
    m = max(int(n_frames), 16)
    if np.isfinite(df_max):
        m = max(m, int(math.ceil(1.0 / (df_max * dt_s))))
    m = 1 << (m - 1).bit_length()
    if m > MAX_SYNTHESIS_SAMPLES:
        raise ValueError(f"vibration: {m} samples needed to resolve the narrowest peak (zeta f0 = "
                         f"{4 * df_max:.3g} Hz) at dt = {dt_s:g} s; at most {MAX_SYNTHESIS_SAMPLES}")
    return m


def synthesize(psd_of_f: Any, m: int, dt_s: float, n_series: int, rng: np.random.Generator) -> np.ndarray:
    """(m, n_series) periodic Gaussian series with one-sided PSD ``psd_of_f(f)`` [m^2/Hz] (module docstring)."""
    df = 1.0 / (m * dt_s)
    f = np.arange(m // 2 + 1) * df
    s = np.asarray(psd_of_f(f), dtype=np.float64)
    s[0] = 0.0
    s[-1] = 0.0                                          # no mean, no Nyquist term
    sd = np.sqrt(s * df)
    A = rng.standard_normal((n_series, f.size)) * sd
    B = rng.standard_normal((n_series, f.size)) * sd
    X = 0.5 * m * (A - 1j * B)                           # irfft: (1/m)[2 Re(X e^{+i})] = A cos + B sin
    return np.fft.irfft(X, n=m, axis=1).T


class Vibration(ModalSeries):
    """Modal vibration OPD (a :class:`~ristretto_grid.optics.disturbances.Disturbance`).

    Attributes: ``noll`` (mode indices), ``coefficients_m`` (n_t, n_modes) [m], ``psd(f, mode)``.
    """

    def __init__(self, vib: VibrationConfig, pupil: Pupil, duration_s: float, dt_s: float,
                 rng: np.random.Generator):
        self.config = vib
        self.noll = vibration_modes(vib)
        if not self.noll:
            raise ValueError("vibration: no mode has a PSD (give peaks, or psd_file with psd_file_modes)")
        self._table = load_psd_file(vib.psd_file) if vib.psd_file else None
        n = n_samples(duration_s, dt_s)
        self.synthesis_samples = synthesis_length(self.config, n, dt_s)
        cols = [synthesize(lambda f, j=j: self.psd(f, j), self.synthesis_samples, dt_s, 1, rng)[:n, 0]
                for j in self.noll]
        super().__init__(zernike_modes(pupil, self.noll), np.stack(cols, axis=1), dt_s, name="vibration")

    def psd(self, f_hz: np.ndarray, mode: int = 2) -> np.ndarray:
        """Analytic one-sided PSD [m^2/Hz] of Noll mode ``mode``'s coefficient."""
        return vibration_psd(self.config, f_hz, mode, table=self._table)
