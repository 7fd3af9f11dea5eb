"""The Fourier model's residual PSD as the end-to-end estimator sees it (like with like).

The end-to-end record's ``residual_psd`` is the estimate of :class:`~ristretto_grid.optics.
spatial_psd.SpatialPsd` (tapered, pre-whitened periodogram) of a residual made by a loop on a
finite modal basis; the Fourier model's ``fourier_psd`` is the true PSD of a residual whose
controlled domain is a sharp region of the frequency plane. Two things part them, both
measured in docs/findings/psf-psd.md, so that a comparison has to put both on one side:

* the estimator's window: its spectral resolution (~2 cycles per pupil) averages the PSD
  over neighbouring frequencies (below 2 cycles per pupil, and next to a steep step such as
  the control radius). :func:`expected_term_estimates` passes a model term through the
  estimator exactly (its expected periodogram, :meth:`SpatialPsd.expected`, from the term's
  structure function).
* the controlled modes are not the sharp domain: the modal projection of a turbulent OPD on
  ``fidelity.n_modes`` KL modes of the HODM leaves the in-band turbulence the modes do not
  span and adds the projection of the out-of-band turbulence onto them (modal aliasing):
  the residual of an ideal, lag-free loop. :func:`modal_fitting_estimate` measures it on
  independent von Karman FFT screens projected on the run's modes, through the same estimator.

An ideal-sensor, noise-free loop then leaves ``servo_lag`` (expected estimate) plus the modal
fitting estimate; the Fourier fitting term is replaced by the latter, not added to it. A single
short run holds few independent samples of the slow low-order residual (1-4 cycles per
pupil), so for one run :func:`servo_lag_on_realization` applies the same law to that run's own
turbulence instead of taking the ensemble mean.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Dict, Sequence

import numpy as np

from ..config import ConfigLike, resolve
from ..optics.spatial_psd import SpatialPsd
from . import psd

#: Oversampling of the fine frequency grid whose structure functions feed the expected estimate
#: (its separations span ``FINE_PAD`` pupils at the pupil's pixel pitch).
FINE_PAD = 4


def structure_function_lookup(psd_opd: np.ndarray, grid: psd.FrequencyGrid, pixel_m: float):
    """``D(ry, rx)`` [m^2] of a 2-D OPD PSD on ``grid`` (whose separation step is ``pixel_m``),
    as a function of separations that are multiples of the pixel (the form
    :meth:`SpatialPsd.expected` takes)."""
    if not np.isclose(grid.separation_step_m, pixel_m):
        raise ValueError(f"the grid's separation step {grid.separation_step_m} m is not the pixel {pixel_m} m")
    d = psd.structure_function(psd_opd, grid, 2 * np.pi)          # 2 pi: the phase at it is the OPD [m]
    c = grid.n // 2

    def lookup(ry: np.ndarray, rx: np.ndarray) -> np.ndarray:
        iy = np.rint(np.asarray(ry) / pixel_m).astype(np.int64) + c
        ix = np.rint(np.asarray(rx) / pixel_m).astype(np.int64) + c
        return d[iy, ix]

    return lookup


def fine_model(config: ConfigLike, wavelengths_m: Sequence[float]):
    """The :class:`~ristretto_grid.fourier.model.FourierModel` of ``config`` at
    ``wavelengths_m`` on the fine grid (``FINE_PAD`` x the pupil, pixel-pitch separations)."""
    from .model import FourierModel
    c = resolve(config).config
    c = dataclasses.replace(c, piaan=dataclasses.replace(c.piaan, wavelengths_m=[float(w) for w in wavelengths_m]))
    model = FourierModel(c, _validated=True)
    model.grid = psd.FrequencyGrid(n=FINE_PAD * model.n_px, dk=1.0 / (FINE_PAD * model.diameter_m))
    return model


def expected_term_estimates(config: ConfigLike, estimator: SpatialPsd, wavelengths_m: Sequence[float],
                            names: Sequence[str] = ("servo_lag",)) -> Dict[str, np.ndarray]:
    """Term name -> (n_wl, n, n) expected estimate [m^2/(cycles/m)^2] of the Fourier model's
    term PSD by ``estimator`` (centred, the estimator's grid), at ``wavelengths_m``."""
    model = fine_model(config, wavelengths_m)
    tps = model.psd_terms()
    out = {}
    for name in names:
        out[name] = np.stack([estimator.expected(structure_function_lookup(tps[name][i], model.grid, estimator.dx))
                              for i in range(len(wavelengths_m))])
    return out


def modal_fitting_estimate(modes: np.ndarray, weights: np.ndarray, estimator: SpatialPsd, r0_500_m: float,
                           outer_scale_m: float, n_pairs: int, rng: np.random.Generator,
                           pad: int = 8) -> Dict[str, np.ndarray]:
    """Mean estimates (n, n) of the residual of an ideal, lag-free modal loop: ``residual`` of
    ``(I - P) phi`` (``P``: the weighted projection on ``modes``, (n_modes, N) unit RMS, with
    ``weights`` (N,) summing to 1, as the ideal sensor's), and ``open_loop`` of ``phi``, over
    ``2 n_pairs`` von Karman OPD screens (r0 at 500 nm, ``outer_scale_m``) drawn by FFT on a
    ``pad`` x larger periodic grid from ``rng``."""
    if int(n_pairs) < 1:
        raise ValueError(f"n_pairs={n_pairs}: at least 1 pair of screens")
    n, dx = estimator.n_px, estimator.dx
    m = pad * n
    f = np.fft.fftfreq(m, dx)
    w = psd.von_karman_opd(np.hypot(f[:, None], f[None, :]), r0_500_m, outer_scale_m)
    w[0, 0] = 0.0
    amp = np.sqrt(w) / (m * dx) * m * m
    mw = np.asarray(modes, dtype=np.float64) * np.asarray(weights, dtype=np.float64)[None, :]
    mt = np.asarray(modes, dtype=np.float64).T
    res = np.zeros((estimator.n, estimator.n))
    ol = np.zeros_like(res)
    for _ in range(int(n_pairs)):
        s = np.fft.ifft2((rng.standard_normal((m, m)) + 1j * rng.standard_normal((m, m))) * amp)
        for part in (s.real, s.imag):
            phi = part[:n, :n].ravel()
            ol += estimator.periodogram(phi)
            res += estimator.periodogram(phi - mt @ (mw @ phi))
    k = 2.0 * int(n_pairs)
    return {"residual": res / k, "open_loop": ol / k}


def servo_lag_on_realization(estimator: SpatialPsd, opd_frames_m: np.ndarray, rate_hz: float, law: Any,
                             frames: Sequence[int]) -> np.ndarray:
    """(n, n) mean estimate, over ``frames``, of the servo-lag residual of the OPD sequence
    ``opd_frames_m`` ((n_frames, N) [m], one map per loop frame at ``rate_hz``): each pixel's
    time series filtered by the law's rejection ``law.rejection(f)`` (an
    :class:`~ristretto_grid.servo.Integrator`, the Fourier model's ``ctrl_r``).

    For a linear loop this is the Fourier servo-lag term on one realization of the turbulence
    (frozen flow: ``E(k . v)`` on every Fourier component) instead of its ensemble mean. It acts
    on every frequency the maps hold, the uncontrolled ones and the screens' sub-pixel content
    aliased onto the pixels included (add the modal fitting, not the Fourier fitting, beside it).
    The filter is causal and periodic in the sequence, so ``frames`` should start after its
    impulse response has decayed (tens of frames)."""
    if not len(frames):
        raise ValueError("frames: at least one frame")
    x = np.asarray(opd_frames_m, dtype=np.float64)
    n_t = x.shape[0]
    e = np.asarray(law.rejection(np.fft.rfftfreq(n_t, 1.0 / float(rate_hz))))
    r = np.fft.irfft(np.fft.rfft(x, axis=0) * e[:, None], n=n_t, axis=0)
    acc = np.zeros((estimator.n, estimator.n))
    for i in frames:
        acc += estimator.periodogram(r[int(i)])
    return acc / len(frames)
