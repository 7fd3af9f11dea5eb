"""Optimized modal gains of the integrator (Gendron & Lena 1994), from pseudo-open-loop telemetry.

The loop's transfer functions (rejection ``E``, noise gain ``<|H|^2>``, stability limit
``g_max(d)``, gain grid) are :mod:`ristretto_grid.servo`. The true residual is ``E phi - H n``,
so for a turbulence PSD ``S(f)`` and white measurement noise of variance ``sigma^2`` per frame
the residual variance of a mode is

    sigma_res^2(g) = int_0^{rate/2} |E(f, g)|^2 S(f) df + sigma^2 <|H|^2>(g).

Estimation from telemetry
-------------------------
The pseudo-open-loop (POL) signal ``pol_k = m_k + applied_k = phi_k + n_k`` is the turbulence
plus the white measurement noise, whatever the loop did. The loop's *measured* residual at
gain g would be ``m = E (phi + n) = E pol``, of variance ``servo(g) + sigma^2 (1 + <|H|^2>)``,
i.e. exactly ``sigma_res^2(g) + sigma^2`` (``<|E|^2> = 1 + <|H|^2>`` for d >= 1): minimising
the measured residual replayed on the telemetry minimises the true residual, whatever the
noise level. Per mode (``optimize_gains``):

* ``method="replay"`` (default): ``<|E_g pol|^2>`` from the Hann-tapered periodogram of the
  whole window (least-squares line removed; the line adds its steady-state error ``(s/g)^2``;
  :func:`replay_cost`), minimised over a geometric grid of ``n_grid`` (96) gains;
* ``method="psd"`` (the textbook form): one-sided Welch PSD of the POL (Hann, ``nperseg =
  min(256, T // 2)``, 50 % overlap, mean removed per segment), noise level ``N0`` = mean of the
  PSD over the top ``noise_band`` (30 %) below Nyquist (where the turbulence of every
  controlled mode has fallen by orders of magnitude at >= 1 kHz frame rates),
  ``sigma^2 = N0 rate / 2``, ``S = max(PSD - N0, 0)``, and ``sigma_res^2(g)`` above. On 0.1 s
  windows the Welch PSD loses the low-frequency power of the low-order modes (see
  :func:`optimize_gains`), hence the default.

Both search ``1e-3 g_cap .. g_cap``, ``g_cap = g_max(d, leak) / gain_margin`` (``gain_margin =
2`` is the classical 6 dB gain margin; at d = 1 the cap is the fixed default 1.0, at d = 2 it is
0.5 against the fixed 0.4), and report the noise variance from the high-frequency plateau
(``noise_var_m2``) and the predicted true residual (``residual_var_m2``). Cost: one FFT of the
(n_modes, T) telemetry and a (n_modes, n_f) x (n_f, n_grid) product.

Public API
----------
``pol_psd(pol_m, rate_hz)``                                 -> (f_hz, psd (n_modes, n_f))
``noise_from_plateau(f_hz, psd, rate_hz)``                  -> N0 per mode [m^2/Hz]
``residual_variance(f_hz, psd_turb, noise_var, gains, ...)`` -> (n_modes, n_gains)
``replay_cost(pol_m, gains, delay_frames, leak=0)``        -> (n_modes, n_gains) measured residual
``emulate_residual_var(pol_m, gains, delay_frames, ...)``   time-domain replay (reference)
``optimize_gains(pol_m, rate_hz, delay_frames, ...)``       -> :class:`GainOptimization`
``GainOptimizer``                                           the per-loop object: telemetry + update schedule
``OptimizedGainController(ModalIntegrator)``                 the controller of ``xao.gain_mode=optimized``
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Tuple

import numpy as np

from ..config import XaoConfig
from ..servo import gain_grid, max_stable_gain, noise_gain, noise_gains, rejection, rejection2
from .controllers import ModalIntegrator
from .telemetry import PolTelemetry


# ------------------------------------------------------------------ telemetry -> PSD -> gains
def pol_psd(pol_m: np.ndarray, rate_hz: float, nperseg: Optional[int] = None) -> Tuple[np.ndarray, np.ndarray]:
    """One-sided Welch PSD [m^2/Hz] of the POL series ``pol_m`` (n_frames, n_modes).

    Returns ``(f_hz (n_f,), psd (n_modes, n_f))``; Hann window, 50 % overlap, mean removed per
    segment (the same numbers as ``scipy.signal.welch(..., detrend="constant")``, ~5x faster
    on (400, 1200) telemetry).
    """
    x = np.asarray(pol_m, dtype=float)
    if x.ndim != 2:
        raise ValueError(f"pol_m of shape {x.shape}: expected (n_frames, n_modes)")
    t = x.shape[0]
    if t < 16:
        raise ValueError(f"{t} frames of telemetry: at least 16 needed for a PSD")
    nps = int(nperseg or min(256, t // 2))
    step = nps - nps // 2
    n_seg = (t - nps) // step + 1
    win = 0.5 - 0.5 * np.cos(2 * np.pi * np.arange(nps) / nps)      # periodic Hann (scipy's)
    xt = np.ascontiguousarray(x.T)                                   # (M, T)
    segs = np.lib.stride_tricks.sliding_window_view(xt, nps, axis=1)[:, ::step][:, :n_seg]   # (M, S, nps)
    segs = segs - segs.mean(axis=2, keepdims=True)
    spec = np.fft.rfft(segs * win, axis=2)
    p = np.mean(spec.real ** 2 + spec.imag ** 2, axis=1) / (float(rate_hz) * np.sum(win ** 2))
    p[:, 1:] *= 2.0
    if nps % 2 == 0:
        p[:, -1] *= 0.5
    return np.fft.rfftfreq(nps, 1.0 / float(rate_hz)), p


def noise_from_plateau(f_hz: np.ndarray, psd: np.ndarray, rate_hz: float, noise_band: float = 0.3) -> np.ndarray:
    """White-noise level ``N0`` [m^2/Hz] per mode: mean of the one-sided PSD over
    ``(1 - noise_band) rate/2 <= f < rate/2`` (the Nyquist bin excluded). ``sigma^2 = N0 rate/2``."""
    nyq = 0.5 * float(rate_hz)
    sel = (f_hz >= (1.0 - noise_band) * nyq) & (f_hz < nyq * (1 - 1e-9))
    if not np.any(sel):
        raise ValueError("no frequency bin in the noise band: telemetry too short")
    return np.mean(psd[:, sel], axis=1)


def _trapezoid_weights(f_hz: np.ndarray) -> np.ndarray:
    w = np.full(f_hz.size, f_hz[1] - f_hz[0])
    w[0] *= 0.5
    w[-1] *= 0.5
    return w


def residual_variance(f_hz: np.ndarray, psd_turb: np.ndarray, noise_var: np.ndarray, gains: np.ndarray,
                      rate_hz: float, delay_frames: int, leak: float = 0.0) -> np.ndarray:
    """``sigma_res^2`` [m^2] (n_modes, n_gains): servo from the turbulence PSD on the Welch grid
    (trapezoid in f) plus ``noise_var x <|H|^2>`` (exact noise gain)."""
    gains = np.asarray(gains, dtype=float)
    e2 = np.abs(rejection(f_hz[:, None], gains[None, :], delay_frames, leak, rate_hz)) ** 2   # (n_f, n_g)
    servo = (psd_turb * _trapezoid_weights(f_hz)[None, :]) @ e2
    ng = noise_gains(delay_frames, leak, gains)
    return servo + np.asarray(noise_var, dtype=float)[:, None] * ng[None, :]


@dataclass
class GainOptimization:
    """Result of one gain optimisation (per mode)."""

    gains: np.ndarray              # (n_modes,) optimal gain within the bound
    noise_var_m2: np.ndarray       # (n_modes,) measurement-noise variance per frame [m^2]
    turb_var_m2: np.ndarray        # (n_modes,) turbulence (POL minus noise) variance [m^2]
    residual_var_m2: np.ndarray    # (n_modes,) predicted residual variance at the optimal gain [m^2]
    gain_cap: float                # the stability bound used (g_max / gain_margin)
    f_hz: np.ndarray
    psd_turb: np.ndarray           # (n_modes, n_f) [m^2/Hz]

    def residual_at(self, gains: np.ndarray, rate_hz: float, delay_frames: int, leak: float = 0.0) -> np.ndarray:
        """Predicted residual variance [m^2] per mode at other gains (n_modes,)."""
        return residual_at_gains(self.f_hz, self.psd_turb, self.noise_var_m2, gains, rate_hz, delay_frames, leak)


def residual_at_gains(f_hz: np.ndarray, psd_turb: np.ndarray, noise_var: np.ndarray, gains: Any,
                      rate_hz: float, delay_frames: int, leak: float = 0.0) -> np.ndarray:
    """``sigma_res^2`` [m^2] of each mode at its own gain ``gains`` (n_modes,) (or one scalar)."""
    g = np.broadcast_to(np.asarray(gains, dtype=float), (psd_turb.shape[0],))
    e2 = np.abs(rejection(f_hz[:, None], g[None, :], delay_frames, leak, rate_hz)) ** 2
    servo = np.einsum("mf,fm->m", psd_turb * _trapezoid_weights(f_hz)[None, :], e2)
    uniq, inv = np.unique(g, return_inverse=True)
    ng = np.array([noise_gain(float(v), delay_frames, leak) for v in uniq])[inv]
    return servo + np.asarray(noise_var, dtype=float) * ng


def pol_statistics(pol_m: np.ndarray, rate_hz: float, noise_band: float = 0.3,
                   nperseg: Optional[int] = None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(f_hz, psd_turb (n_modes, n_f) [m^2/Hz], noise_var_m2 (n_modes,))`` of a POL series:
    steps 1-3 of the module docstring."""
    f, p = pol_psd(pol_m, rate_hz, nperseg)
    n0 = noise_from_plateau(f, p, rate_hz, noise_band)
    return f, np.maximum(p - n0[:, None], 0.0), n0 * 0.5 * float(rate_hz)


def emulate_residual_var(pol_m: np.ndarray, gains: np.ndarray, delay_frames: int, leak: float = 0.0,
                         skip: int = 0) -> np.ndarray:
    """Mean square *measured* residual of the integrator replayed on a POL series.

    ``pol_m`` (T, n_modes); ``gains`` (n_modes,) or (G, n_modes) (G candidate gains per mode).
    Replays ``m_k = pol_k - a_{k-d}``, ``a_k = (1-leak) a_{k-1} + g m_k`` from a state equal to
    the window's mean POL (an offset of the starting state would bias the choice against low
    gains, whose transient outlasts the window), and returns ``mean_{k >= skip} m_k^2`` (same shape as
    ``gains``). For a linear loop ``m = E (phi + n)`` and the true residual is ``E phi - H n``,
    whose variance is exactly this minus ``sigma_n^2`` (``<|E|^2> = 1 + <|H|^2>`` for d >= 1):
    minimising it over g minimises the true residual, with no PSD resolution limit.
    """
    x = np.asarray(pol_m)
    dt = np.float32 if x.dtype == np.float32 else np.float64
    x = x.astype(dt, copy=False)
    g = np.asarray(gains).astype(dt)
    t = x.shape[0]
    d = int(delay_frames)
    a = np.broadcast_to(x.mean(axis=0), g.shape).astype(dt)
    ring = np.broadcast_to(a, (d,) + g.shape).copy()
    acc = np.zeros(g.shape, dtype=np.float64)
    e = np.empty(g.shape, dtype=dt)
    keep = dt(1.0 - float(leak))
    for k in range(t):
        np.subtract(x[k], ring[k % d], out=e)
        if k >= skip:
            acc += e * e
        if leak:
            a *= keep
        e *= g
        a += e
        ring[k % d] = a
    return acc / max(1, t - skip)


def _tapered_periodogram(pol_m: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares line removed, Hann-tapered full-window periodogram ``p`` (n_modes, n_f),
    normalised so that ``p @ |E|^2`` is the mean square of ``E x`` for a stationary ``x``;
    the frequencies ``f / rate`` and the slopes ``s`` (n_modes,) [m / frame] of the line."""
    x = np.ascontiguousarray(np.asarray(pol_m, dtype=float).T)     # (M, T)
    t = x.shape[1]
    u = np.arange(t) - 0.5 * (t - 1)
    slope = x @ u / np.sum(u * u)
    mean = x @ np.full(t, 1.0 / t)
    han = 0.5 - 0.5 * np.cos(2 * np.pi * (np.arange(t) + 0.5) / t)
    xd = x * han[None, :]                                              # (x - mean - slope u) han
    xd -= np.stack([mean, slope], axis=1) @ np.stack([han, u * han])
    spec = np.fft.rfft(xd, axis=1)
    p = spec.real ** 2 + spec.imag ** 2
    w = np.full(p.shape[1], 2.0)
    w[0] = 1.0
    if t % 2 == 0:
        w[-1] = 1.0
    p *= w[None, :] / (t * np.sum(han * han))
    return p, np.fft.rfftfreq(t), slope


def _plateau_variance(p: np.ndarray, fr: np.ndarray, noise_band: float = 0.3) -> np.ndarray:
    """White-noise variance per frame from the top ``noise_band`` of a periodogram ``p`` of
    :func:`_tapered_periodogram` (a white sequence of variance sigma^2 has ``p = 2 sigma^2 / T``
    per one-sided bin; the Nyquist bin excluded)."""
    t = 2 * (p.shape[1] - 1) if fr[-1] == 0.5 else 2 * p.shape[1] - 1
    sel = (fr >= (1.0 - noise_band) * 0.5) & (fr < 0.5 * (1 - 1e-9))
    return np.mean(p[:, sel], axis=1) * t / 2.0


def replay_cost(pol_m: np.ndarray, gains: np.ndarray, delay_frames: int, leak: float = 0.0,
                per_mode: bool = False) -> np.ndarray:
    """Mean square *measured* residual ``<|E_g pol|^2>`` of the integrator replayed on a POL
    window (n_frames, n_modes), in the frequency domain.

    The window's least-squares line (slope ``s`` per frame) is removed; the rest goes through
    ``|E_g(f)|^2`` on the Hann-tapered periodogram of the *whole* window (resolution rate/T, no
    segment averaging, no per-segment mean removal); the line adds its steady-state error
    ``(s / g)^2`` (a leak-free integrator at any delay; approximate with a leak).
    ``gains`` (n_gains,) -> (n_modes, n_gains); with ``per_mode=True`` one gain per mode
    (n_modes,) -> (n_modes,). Checked against the loop run on the whole series (tests).
    """
    p, fr, slope = _tapered_periodogram(pol_m)
    g = np.asarray(gains, dtype=float)
    if per_mode:
        e2 = rejection2(fr[None, :], g[:, None], delay_frames, leak)
        return np.sum(p * e2, axis=1) + (slope / g) ** 2
    e2 = rejection2(fr[:, None], g[None, :], delay_frames, leak)     # (F, G)
    return p @ e2 + (slope[:, None] / g[None, :]) ** 2


def optimize_gains(pol_m: np.ndarray, rate_hz: float, delay_frames: int, leak: float = 0.0,
                   gain_margin: float = XaoConfig.gain_margin, n_grid: int = 96, noise_band: float = 0.3,
                   nperseg: Optional[int] = None, method: str = "replay") -> GainOptimization:
    """Per-mode gains minimising the residual variance, from a POL series (n_frames, n_modes) [m].

    ``method="replay"`` (default): minimise the measured residual of the loop replayed on the
    telemetry, ``<|E_g pol|^2> = sigma_res^2(g) + sigma_n^2`` (:func:`replay_cost`), over
    ``n_grid`` gains up to the bound. ``method="psd"``: the textbook form of the module
    docstring (Welch PSD minus the noise plateau, times ``|E|^2``, plus ``sigma_n^2 <|H|^2>``).
    Why replay is the default: on 0.1 s windows the Welch PSD (20 Hz resolution at 2 kHz, mean
    removed per segment) loses the low-frequency power of the low-order modes, so the PSD form
    underestimated their servo error and chose too low gains (modal bench, 2 kHz, delay 2,
    10 nm noise, 24 frozen-flow modes: 67 nm residual on the first mode against 8 nm at the
    fixed gain 0.4). The replay's choice costs <= 2 % above the best gain of the loop run on
    the whole series (tests; a time-domain replay, :func:`emulate_residual_var`, was up to 5 %
    off from its start-up transient and 20x slower). Both use the noise plateau of the Welch PSD
    for ``noise_var_m2``; ``residual_var_m2`` is the predicted true residual (replay: the cost
    minus ``sigma_n^2``).
    """
    grid = gain_grid(delay_frames, leak, gain_margin, n_grid)
    if method == "psd":
        f, turb, noise_var = pol_statistics(pol_m, rate_hz, noise_band, nperseg)
        cost = residual_variance(f, turb, noise_var, grid, rate_hz, delay_frames, leak)
        i = np.argmin(cost, axis=1)
        res = cost[np.arange(cost.shape[0]), i]
        turb_var = turb @ _trapezoid_weights(f)
        psd_turb = turb
    elif method == "replay":
        p, fr, slope = _tapered_periodogram(pol_m)
        noise_var = _plateau_variance(p, fr, noise_band)
        e2 = rejection2(fr[:, None], grid[None, :], delay_frames, leak)
        cost = p @ e2 + (slope[:, None] / grid[None, :]) ** 2
        i = np.argmin(cost, axis=1)
        res = np.maximum(cost[np.arange(cost.shape[0]), i] - noise_var, 0.0)
        f = fr * float(rate_hz)
        # one-sided PSD [m^2/Hz] of the tapered periodogram minus the plateau (diagnostics)
        t = np.asarray(pol_m).shape[0]
        psd_turb = np.maximum(p - 2.0 * noise_var[:, None] / t, 0.0) / (f[1] - f[0])
        turb_var = np.maximum(np.sum(p, axis=1) - noise_var, 0.0) + (slope * t) ** 2 / 12.0
    else:
        raise ValueError(f"method={method!r}: one of replay, psd")
    return GainOptimization(gains=grid[i], noise_var_m2=noise_var, turb_var_m2=turb_var, residual_var_m2=res,
                            gain_cap=float(grid[-1]), f_hz=f, psd_turb=psd_turb)


# ------------------------------------------------------------------ the loop's object
class GainOptimizer:
    """Buffers POL telemetry in steady state and re-optimises the gains every ``update_s``.

    Used by :class:`OptimizedGainController` (and by the predictive controller's fallback
    integrator). :meth:`observe` is called once per frame with the POL and the frame's
    ``gain_scale`` / ``b_active``; it returns a :class:`GainOptimization` on the frames where
    an update happened (else ``None``). First update: once the loop has been steady (every
    ``gain_scale`` 0 or 1, same controlled modes, same ``b_active``) for ``settle_s`` plus a full
    ``window_s`` of telemetry; then every ``update_s`` on the latest ``window_s``.
    """

    def __init__(self, n_modes: int, rate_hz: float, delay_frames: int, leak: float = 0.0,
                 update_s: float = XaoConfig.gain_update_s, window_s: float = XaoConfig.gain_window_s,
                 settle_s: float = XaoConfig.control_settle_s, gain_margin: float = XaoConfig.gain_margin,
                 n_grid: int = 96):
        self.rate_hz = float(rate_hz)
        self.delay_frames = int(delay_frames)
        self.leak = float(leak)
        self.gain_margin = float(gain_margin)
        self.n_grid = int(n_grid)
        self.update_frames = max(1, int(round(update_s * rate_hz)))
        self.telemetry = PolTelemetry(n_modes, max(32, int(round(window_s * rate_hz))),
                                      int(round(settle_s * rate_hz)))
        self.last: Optional[GainOptimization] = None
        self.n_updates = 0
        self._countdown: Optional[int] = None

    @property
    def gain_cap(self) -> float:
        return max_stable_gain(self.delay_frames, self.leak) / self.gain_margin

    def reset(self) -> None:
        self.telemetry.restart()
        self._countdown = None

    def observe(self, pol_m: np.ndarray, gain_scale: np.ndarray, b_active: bool) -> Optional[GainOptimization]:
        if self.telemetry.push(pol_m, gain_scale, b_active):
            self._countdown = None               # telemetry restarted
        if not self.telemetry.full:
            return None
        if self._countdown is None:
            self._countdown = 0                  # first full window: update now
        if self._countdown > 0:
            self._countdown -= 1
            return None
        self._countdown = self.update_frames - 1
        self.last = optimize_gains(self.telemetry.series(), self.rate_hz, self.delay_frames, self.leak,
                                   self.gain_margin, self.n_grid)
        self.n_updates += 1
        return self.last


class OptimizedGainController(ModalIntegrator):
    """``xao.gain_mode=optimized``: today's integrator whose per-mode gains are re-optimised
    from its own POL telemetry (:class:`GainOptimizer`). Before the B-WFS hand-over the update
    writes ``gains`` on every mode; after it, ``gains_b`` on modes ``b_lo:b_hi`` and ``gains`` on
    the others (each WFS keeps its own optimised gains). Modes with ``gain_scale = 0`` keep
    their gains. The initial gains are the fixed ones, clipped to the bound
    ``g_max(d) / gain_margin`` (unchanged for the grid's settings: 1.0 at d = 1, 0.4 and the
    B-WFS 0.5 at d = 2).

    ``pol_includes_lodm``: the loop passes the LODM's modal shape of every frame
    (:meth:`set_external_m`, control/telemetry.py ``LodmModalShape``), so the POL of the
    offloaded modes is their turbulence (without it the median optimized gain of modes 1-20
    came out 0.15 instead of 0.40, quick, p50, 4 kHz)."""

    pol_includes_lodm = True

    def __init__(self, n_modes: int, delay_frames: int, gains: Any, gains_b: Any,
                 b_range: Tuple[int, int] = (0, 0), leak: float = 0.0, *, rate_hz: float,
                 update_s: float = XaoConfig.gain_update_s, window_s: float = XaoConfig.gain_window_s,
                 settle_s: float = XaoConfig.control_settle_s, gain_margin: float = XaoConfig.gain_margin):
        super().__init__(n_modes, delay_frames, gains, gains_b, b_range, leak)
        self.optimizer = GainOptimizer(n_modes, rate_hz, delay_frames, leak, update_s, window_s, settle_s,
                                       gain_margin)
        self.fixed_gains = self.gains.copy()
        self.fixed_gains_b = self.gains_b.copy()
        cap = self.optimizer.gain_cap                 # never start above the bound either
        for g in (self.gains, self.gains_b):
            g[g > cap * (1 + 1e-8)] = cap
        self._ext = np.zeros(self.n_modes)

    def set_external_m(self, external_m: np.ndarray, external_future_m: Optional[np.ndarray] = None) -> None:
        """Optional: the modal shape [m OPD RMS] that other correctors (the LODM's offloaded
        part, projected on the modes) add during the current frame; it enters the POL
        (``measurement + applied + external``) from this frame on (kept until set again).
        ``external_future_m`` is accepted for the predictor's signature and not used."""
        self._ext[:] = external_m

    def reset(self) -> None:
        super().reset()
        self.optimizer.reset()

    def step(self, measurement_m: np.ndarray, gain_scale: np.ndarray, b_active: bool,
             compensation: Optional[np.ndarray] = None) -> None:
        resid = measurement_m if compensation is None else compensation * measurement_m   # residual estimate
        pol = resid + self.applied_m() + self._ext
        res = self.optimizer.observe(pol, gain_scale, b_active)
        if res is not None:
            apply_optimized_gains(self, res.gains, gain_scale, b_active)
        super().step(measurement_m, gain_scale, b_active, compensation)


def apply_optimized_gains(ctrl: Any, new_gains: np.ndarray, gain_scale: np.ndarray, b_active: bool) -> None:
    """Write per-mode ``new_gains`` into ``ctrl.gains`` / ``ctrl.gains_b`` (see
    :class:`OptimizedGainController`)."""
    on = np.asarray(gain_scale) > 0
    lo, hi = ctrl.b_lo, ctrl.b_hi
    if b_active and hi > lo:
        sel_r = on.copy()
        sel_r[lo:hi] = False
        ctrl.gains[sel_r] = new_gains[sel_r]
        sb = on[lo:hi]
        ctrl.gains_b[sb] = new_gains[lo:hi][sb]
    else:
        ctrl.gains[on] = new_gains[on]
