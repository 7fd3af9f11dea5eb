"""A discrete modal loop on given turbulence time series: the test bench of the control laws.

``run_modal_loop(controller, turbulence_m, noise_std_m, rng)`` runs, per frame k,

    applied = controller.applied_m()           (the command written d frames ago)
    residual_k = phi_k - applied               (true residual, recorded)
    m_k = residual_k + n_k,  n_k ~ N(0, noise_std_m^2)   (linear WFS, optical gain 1)
    controller.step(m_k, gain_scale_k, b_active_k)

exactly the frame order of :mod:`ristretto_grid.control.loop`, without optics. It needs no
instrument, so the physics of the control laws is tested on known statistics.

``frozen_flow_modes(...)`` gives the modal time series of one frozen-flow layer (a von Karman
screen translated at ``wind_mps``) projected on pupil-windowed Fourier modes along the wind.

Public API: ``run_modal_loop``, ``frozen_flow_modes``, ``ar2_series``, ``LoopResult``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np


@dataclass
class LoopResult:
    residual_m: np.ndarray        # (n_frames, n_modes) true residual [m]
    command_m: np.ndarray         # (n_frames, n_modes) applied command [m]
    diverged: bool

    def residual_var_m2(self, start: int = 0) -> np.ndarray:
        """Per-mode mean square residual from frame ``start`` [m^2]."""
        r = self.residual_m[start:]
        return np.mean(r * r, axis=0)


def run_modal_loop(controller: Any, turbulence_m: np.ndarray, noise_std_m: Any = 0.0,
                   rng: Optional[np.random.Generator] = None,
                   gain_scale: Optional[Callable[[int], np.ndarray]] = None,
                   b_active: Optional[Callable[[int], bool]] = None,
                   divergence_m: float = np.inf, external_m: Optional[np.ndarray] = None,
                   tell_external: bool = True, tell_future: bool = True) -> LoopResult:
    """Closed loop of ``controller`` on ``turbulence_m`` (n_frames, n_modes) [m].

    ``noise_std_m``: scalar or (n_modes,) white measurement noise per frame [m]; ``rng`` its
    generator (required when the noise is not zero). ``gain_scale(k)``/``b_active(k)``: the
    sequencer's per-frame inputs (default all ones / False). A residual RMS over the modes
    above ``divergence_m`` stops the run (``diverged=True``, the rest NaN). ``external_m``
    (n_frames, n_modes): a shape added by another corrector (an LODM) in each frame, subtracted
    from the residual and, with ``tell_external``, passed to ``controller.set_external_m``
    (with the shape of frame k + d as the future one when ``tell_future``).
    """
    phi = np.asarray(turbulence_m, dtype=float)
    t, m = phi.shape
    sig = np.broadcast_to(np.asarray(noise_std_m, dtype=float), (m,))
    if np.any(sig > 0) and rng is None:
        raise ValueError("a noise generator rng is needed when noise_std_m > 0")
    ones = np.ones(m)
    res = np.full((t, m), np.nan)
    cmd = np.full((t, m), np.nan)
    noisy = bool(np.any(sig > 0))
    for k in range(t):
        applied = controller.applied_m()
        r = phi[k] - applied
        if external_m is not None:
            r = r - external_m[k]
            if tell_external:
                fut = external_m[min(k + controller.delay_frames, t - 1)] if tell_future else None
                controller.set_external_m(external_m[k], fut)
        res[k] = r
        cmd[k] = applied
        if not np.all(np.isfinite(r)) or np.sqrt(np.mean(r * r)) > divergence_m:
            return LoopResult(res, cmd, True)
        meas = r + sig * rng.standard_normal(m) if noisy else r.copy()
        controller.step(meas, ones if gain_scale is None else gain_scale(k),
                        False if b_active is None else bool(b_active(k)))
    return LoopResult(res, cmd, False)


def frozen_flow_modes(n_modes: int, n_frames: int, rate_hz: float, wind_mps: float = 10.0,
                      r0_m: float = 0.15, outer_scale_m: float = 20.0, diameter_m: float = 8.0,
                      seed: int = 0, cycles: Optional[np.ndarray] = None) -> np.ndarray:
    """Modal OPD time series [m] (n_frames, n_modes) of one frozen-flow layer.

    A 1-D cut of a von Karman OPD screen (1-D spectrum ``~ (k^2 + L0^-2)^(-4/3)``, scaled to
    the structure function of ``r0_m`` at 500 nm) moves by ``wind_mps / rate_hz`` per frame
    (one sample, so no interpolation); mode j is the pupil-windowed cosine/sine of
    ``cycles[j]`` cycles per pupil (default 1, 1, 2, 2, 3, 3, ...: cos and sin pairs), normalised
    to unit RMS over the pupil. Its coefficient is the projection of the screen on the mode
    at each frame: a signal whose temporal spectrum sits at ``f ~ cycles x wind / D``.
    """
    rng = np.random.default_rng(seed)
    dx = wind_mps / rate_hz
    n_pup = max(8, int(round(diameter_m / dx)))
    n = int(2 ** np.ceil(np.log2(n_frames + n_pup + 1)))
    k = np.fft.rfftfreq(n, dx)
    # 1-D von Karman (Kolmogorov 1-D cut ~ 0.0229 * 2pi-ish constant: normalised below)
    spec = (k ** 2 + outer_scale_m ** -2) ** (-4 / 3)
    spec[0] = 0.0
    amp = np.sqrt(spec / (2 * n * dx))
    z = (rng.standard_normal(k.size) + 1j * rng.standard_normal(k.size)) * amp
    screen = np.fft.irfft(z, n) * n
    # scale to r0: D(r) = 6.88 (r/r0)^(5/3) rad^2 at 500 nm, matched at r = 0.1 D
    lag = max(1, int(round(0.1 * diameter_m / dx)))
    d_meas = np.mean((screen[lag:] - screen[:-lag]) ** 2)
    d_want = 6.88 * (lag * dx / r0_m) ** (5 / 3) * (500e-9 / (2 * np.pi)) ** 2
    screen *= np.sqrt(d_want / d_meas)
    x = (np.arange(n_pup) + 0.5) / n_pup - 0.5               # pupil coordinate / D
    if cycles is None:
        cycles = np.repeat(np.arange(1, n_modes // 2 + 2), 2)[:n_modes]
    out = np.empty((n_frames, n_modes))
    for j in range(n_modes):
        c = float(cycles[j])
        mode = np.cos(2 * np.pi * c * x) if j % 2 == 0 else np.sin(2 * np.pi * c * x)
        mode /= np.sqrt(np.mean(mode ** 2))
        # coefficient at frame t: mean over the pupil of screen[t : t + n_pup] * mode
        corr = np.fft.irfft(np.fft.rfft(screen) * np.conj(np.fft.rfft(mode, n)), n)
        out[:, j] = corr[:n_frames] / n_pup
    return out


def ar2_series(n_frames: int, n_modes: int, rate_hz: float, f0_hz: Any, q: float = 20.0,
               std_m: Any = 1e-7, seed: int = 0) -> np.ndarray:
    """Stationary AR(2) processes (n_frames, n_modes): a resonance at ``f0_hz`` with quality
    ``q`` (pole radius ``exp(-pi f0 / (q rate))``), scaled to ``std_m`` [m]."""
    rng = np.random.default_rng(seed)
    f0 = np.broadcast_to(np.asarray(f0_hz, dtype=float), (n_modes,))
    rho = np.exp(-np.pi * f0 / (q * rate_hz))
    a1 = 2 * rho * np.cos(2 * np.pi * f0 / rate_hz)
    a2 = -rho ** 2
    burn = 2000
    e = rng.standard_normal((n_frames + burn, n_modes))
    x = np.zeros((n_frames + burn, n_modes))
    for t in range(2, n_frames + burn):
        x[t] = a1 * x[t - 1] + a2 * x[t - 2] + e[t]
    x = x[burn:]
    return x / x.std(axis=0) * np.broadcast_to(np.asarray(std_m, dtype=float), (n_modes,))
