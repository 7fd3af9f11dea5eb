"""Predictive modal control: a per-mode linear predictor of the pseudo-open-loop signal.

Estimator
---------
Per mode, a direct ``d``-step-ahead linear predictor of order ``p`` of the POL signal
(``pol_k = measurement_m(k) + applied_m(k)``, turbulence + measurement noise; ``d`` =
``delay_frames``, the command written at frame k acts during frame k + d):

    pol_hat_{k+d} = sum_{j=0}^{p-1} w_j pol_{k-j}

learned by ridge-regularised least squares on the latest ``window_s`` of POL telemetry recorded
in steady state (:class:`~ristretto_grid.control.telemetry.PolTelemetry`):
``w = (X^T X + lambda tr(X^T X)/p I)^-1 X^T y`` with ``lambda = regularisation`` (relative to
the mean regressor power). Because the target's noise is independent of the regressors, least
squares on noisy POL is the Wiener (minimum mean-square) predictor of the *turbulence* from noisy
past data: it averages the noise as well as it extrapolates, per mode. Solved for all modes at
once (batched p x p systems); the per-frame prediction is one (p, n_modes) multiply-and-sum.
This is the per-mode (diagonal) case of the data-driven predictors of Guyon & Males (2017); the
cross-mode terms of their EOF filter are left out (cost: p x n_modes instead of p x n_modes^2
per frame). Frozen flow does couple modes across time lags, so a full EOF filter can predict
better than this; not done.

Training window and update rate
-------------------------------
``window_s`` (default 0.1 s: 400 frames at 4 kHz, 200 at 2 kHz) of steady-state telemetry, the
first fit as soon as the window is full after ``settle_s`` (default 0.02 s) of steady loop, then
every ``update_s`` (default 0.1 s) on the latest window. Validation: the first 80 % of the
window fits, the last 20 % validates; a mode is handed to the predictor only if its validation
POL-domain error ``e_val^2`` (true error + sigma_n^2) is below the integrator's measured
residual at its current gain replayed on the same window (true residual + sigma_n^2,
:func:`~.modal_gains.replay_cost`); then the fit is repeated on the whole window.

Control law and guard
---------------------
For a predicted mode the command state is the prediction itself, ``a_k = pol_hat_{k+d}`` (minus
the other correctors' future shape, :meth:`PredictiveController.set_external_m`; it enters the
same delay line and acts at k + d); the other modes run the integrator
``a <- (1 - leak) a + g gain_scale m`` (the fall-back law, bump-less: the integrator continues
from the last predicted command). The guard runs, per fitted mode, a *shadow integrator* on the
POL (the integrator's recursion at its current gains, so its error ``e_s`` is what the
integrator would measure now) and exponential running means (time constant ``guard_tau_s``,
default 0.01 s) of ``e_s^2`` and of the squared prediction error ``(pol_k - pol_hat_k)^2``
(both are POL-domain errors: the true residual plus the noise variance, so they compare
directly). A mode goes back to the integrator as soon as its prediction error exceeds
``guard_ratio`` (1.2) times the shadow's (or is not finite), and returns to the predictor when
it is below ``1 / guard_ratio`` times it (hysteresis); counted in ``n_guard_trips`` /
``n_guard_returns``. A fit re-initialises both running means from the validation error and the
integrator's replayed error. A frame that is not steady (bootstrap ramp, a change of the
controlled modes) or :meth:`reset` (loss of lock) hands every mode back to the integrator until
the next fit and restarts the telemetry. At the B-WFS hand-over the predictor keeps running
(guarded) and the telemetry restarts, so the next fit uses the new sensor's noise.

Cost: a frame without fit is a few (p, n_modes) and (n_modes,) vector operations; a fit (every
``update_s``) is amortised over its frames. ``pipelines/bench_predictor.py`` measures both as
ratios to the paper R-WFS matvec (1200 x 5400 float32) timed in the same process; the figures
are in docs/performance.md.

Public API
----------
``fit_predictor(pol_m, order, delay_frames, regularisation)`` -> weights (order, n_modes)
``predict(weights, history)``                                 -> (n_modes,)
``PredictiveController(Controller)``                          ``xao.controller=predictive``
"""
from __future__ import annotations

from typing import Any, Optional, Tuple

import numpy as np

from ..config import XaoConfig
from ..servo import max_stable_gain, rejection2
from .controllers import Controller
from .modal_gains import GainOptimizer, _plateau_variance, _tapered_periodogram, apply_optimized_gains
from .telemetry import PolTelemetry


def lag_products(pol_m: np.ndarray, order: int, delay_frames: int, start: int = 0,
                 stop: Optional[int] = None) -> np.ndarray:
    """Sums of lagged products ``S[m, a, b] = sum_i v_a(t_i) v_b(t_i)`` (n_modes, order+1, order+1)
    over the regression pairs ``i`` in ``[start, stop)``: ``v_j(t) = pol_{t-j}`` (j < order)
    and ``v_order(t) = pol_{t+d}`` (the target). Pair i has ``t_i = order - 1 + i``."""
    x = np.ascontiguousarray(np.asarray(pol_m, dtype=float).T)      # (M, T)
    t = x.shape[1]
    n_pairs = t - order - delay_frames + 1
    stop = n_pairs if stop is None else min(int(stop), n_pairs)
    if stop - start < 1:
        raise ValueError("no regression pair in the range")
    t0 = order - 1 + start
    n = stop - start
    cols = [x[:, t0 - j: t0 - j + n] for j in range(order)] + [x[:, t0 + delay_frames: t0 + delay_frames + n]]
    out = np.empty((x.shape[0], order + 1, order + 1))
    for a in range(order + 1):
        for b in range(a, order + 1):
            v = np.einsum("mi,mi->m", cols[a], cols[b])
            out[:, a, b] = v
            out[:, b, a] = v
    return out


def solve_predictor(S: np.ndarray, regularisation: float) -> np.ndarray:
    """Ridge solution (n_modes, order) from lag products ``S`` (see :func:`lag_products`)."""
    p = S.shape[1] - 1
    G = S[:, :p, :p]
    b = S[:, :p, p]
    tr = np.trace(G, axis1=1, axis2=2) / p
    lam = regularisation * np.where(tr > 0, tr, 1.0)
    G = G + lam[:, None, None] * np.eye(p)[None]
    return np.linalg.solve(G, b[:, :, None])[:, :, 0]


def prediction_error2(S: np.ndarray, w: np.ndarray, n_pairs: int) -> np.ndarray:
    """Mean square prediction error of weights ``w`` (n_modes, order) on the pairs of ``S``."""
    p = S.shape[1] - 1
    G, b, yy = S[:, :p, :p], S[:, :p, p], S[:, p, p]
    quad = np.einsum("mi,mij,mj->m", w, G, w)
    return (yy - 2 * np.einsum("mi,mi->m", w, b) + quad) / max(1, n_pairs)


def fit_predictor(pol_m: np.ndarray, order: int, delay_frames: int,
                  regularisation: float = XaoConfig.predictor_regularisation) -> np.ndarray:
    """Ridge least-squares ``delay_frames``-step predictor of each mode's POL series
    ``pol_m`` (n_frames, n_modes). Returns weights (order, n_modes): row j multiplies
    ``pol_{k-j}``."""
    t = np.asarray(pol_m).shape[0]
    if t - order - delay_frames + 1 < 2 * order:
        raise ValueError(f"{t} frames of telemetry: too few for an order-{order} predictor over "
                         f"{delay_frames} frames (need >= {3 * order + delay_frames - 1})")
    S = lag_products(pol_m, int(order), int(delay_frames))
    return np.ascontiguousarray(solve_predictor(S, float(regularisation)).T)


def predict(weights: np.ndarray, history: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
    """``sum_j w_j pol_{k-j}``: ``history`` (order, n_modes), row 0 the newest; ``out`` a
    (order, n_modes) work array."""
    prod = np.multiply(weights, history, out=out)
    return np.add.reduce(prod, axis=0)


class PredictiveController(Controller):
    """``xao.controller=predictive``: per-mode POL predictor with an integrator fall-back
    (module docstring). ``optimize_fallback_gains=True`` (``xao.gain_mode=optimized``) also
    optimises the fall-back integrator's gains from the same telemetry.

    Diagnostics: ``predicted`` (n_modes,) bool, the modes on the predictor now; ``qualified``
    the modes fitted (the guard may hand them over either way); ``n_fits``; ``n_guard_trips`` /
    ``n_guard_returns`` (mode hand-backs / returns by the guard); ``weights`` (order, n_modes);
    ``last_fit`` (validation and integrator errors, noise variance per mode [m^2]).

    ``pol_includes_lodm = False``: the end-to-end loop does not pass the LODM's shape
    (:meth:`set_external_m`), so the predictor predicts ``turbulence - LODM`` on the offloaded
    modes. Measured (tests/test_control_e2e.py setting: quick, ideal sensor, frozen flow, 2 kHz,
    delay 2, LODM offload at 500 Hz): residual in modes 1-20 0.49 nm as it is, against 4.8 nm told the
    current shape and ~4 nm told its rise towards the current target. Why: the loop decides the
    offload of a frame *after* the command (from ``state_m()``), so the d commands in flight do
    not know the offloaded step and over-correct it for d frames after every offload (a
    predictor that sees ``turbulence - LODM`` apparently learns that series' offload-driven
    decay instead; not analysed further). Telling it would need the frame's own offload inside
    the predicted command (not done).
    """

    pol_includes_lodm = False

    def __init__(self, n_modes: int, delay_frames: int, gains: Any, gains_b: Any,
                 b_range: Tuple[int, int] = (0, 0), leak: float = 0.0, *, rate_hz: float,
                 order: int = XaoConfig.predictor_order, window_s: float = XaoConfig.predictor_window_s,
                 update_s: float = XaoConfig.predictor_update_s, settle_s: float = XaoConfig.control_settle_s,
                 regularisation: float = XaoConfig.predictor_regularisation,
                 guard_ratio: float = XaoConfig.predictor_guard_ratio,
                 guard_tau_s: float = XaoConfig.predictor_guard_tau_s, optimize_fallback_gains: bool = False,
                 gain_update_s: float = XaoConfig.gain_update_s, gain_window_s: float = XaoConfig.gain_window_s,
                 gain_margin: float = XaoConfig.gain_margin):
        # Self-contained state (only the Controller ABC's names are shared with
        # control/controllers.py, so this class does not depend on its base's internals).
        if int(delay_frames) < 1:
            raise ValueError(f"delay_frames={delay_frames}: must be >= 1 frame")
        self.n_modes = int(n_modes)
        self.delay_frames = int(delay_frames)
        self.b_lo, self.b_hi = int(b_range[0]), int(b_range[1])
        if not 0 <= self.b_lo <= self.b_hi <= self.n_modes:
            raise ValueError(f"b_range={b_range}: must satisfy 0 <= b_lo <= b_hi <= n_modes={n_modes}")
        self.gains = np.broadcast_to(np.asarray(gains, dtype=float), (self.n_modes,)).copy()
        self.gains_b = np.broadcast_to(np.asarray(gains_b, dtype=float), (self.b_hi - self.b_lo,)).copy()
        self.leak = float(leak)
        self._ring = np.zeros((self.delay_frames, self.n_modes))   # delay line: commands in flight
        self._ptr = 0
        if order < 1:
            raise ValueError(f"predictor order={order}: must be >= 1")
        if guard_ratio <= 0:
            raise ValueError(f"guard_ratio={guard_ratio}: must be > 0")
        self.rate_hz = float(rate_hz)
        self.order = int(order)
        self.regularisation = float(regularisation)
        self.guard_ratio = float(guard_ratio)
        self.guard_alpha = min(1.0, 1.0 / max(1.0, guard_tau_s * rate_hz))
        self.update_frames = max(1, int(round(update_s * rate_hz)))
        self.gain_margin = float(gain_margin)
        win = max(int(round(window_s * rate_hz)), 3 * self.order + self.delay_frames + 16)
        self.telemetry = PolTelemetry(n_modes, win, int(round(settle_s * rate_hz)))
        self.gain_optimizer = (GainOptimizer(n_modes, rate_hz, delay_frames, leak, gain_update_s, gain_window_s,
                                             settle_s, gain_margin) if optimize_fallback_gains else None)
        self.weights = np.zeros((self.order, self.n_modes))
        self.predicted = np.zeros(self.n_modes, dtype=bool)
        self._a = np.zeros(self.n_modes)
        self._hist = np.zeros((self.order, self.n_modes))          # POL, row 0 newest
        self._work = np.empty((self.order, self.n_modes))
        self._ext = np.zeros(self.n_modes)
        self._ext_future = np.zeros(self.n_modes)
        self._pred_ring = np.zeros((self.delay_frames, self.n_modes))   # predictions of frames k..k+d-1
        self.qualified = np.zeros(self.n_modes, dtype=bool)        # fitted, may be predicted
        self._e2 = np.zeros(self.n_modes)                              # running MS prediction error
        self._e2_int = np.zeros(self.n_modes)                          # running MS shadow-integrator error
        self._shadow_a = np.zeros(self.n_modes)
        self._shadow_ring = np.zeros((self.delay_frames, self.n_modes))
        self._countdown: Optional[int] = None
        self._guard_hold = 0
        self.n_fits = 0
        self.n_guard_trips = 0
        self.n_guard_returns = 0
        self.last_fit: dict = {}

    # ------------------------------------------------------------------ interface
    def reset(self) -> None:
        self._a[:] = 0.0
        self._ring[:] = 0.0
        self._ptr = 0
        self._hist[:] = 0.0
        self._pred_ring[:] = 0.0
        self._shadow_a[:] = 0.0
        self._shadow_ring[:] = 0.0
        self._handback_all()
        self.telemetry.restart()
        self._countdown = None
        if self.gain_optimizer is not None:
            self.gain_optimizer.reset()

    def applied_m(self) -> np.ndarray:
        return self._ring[self._ptr]

    def state_m(self) -> np.ndarray:
        return self._a

    def _fallback_gains(self, b_active: bool) -> np.ndarray:
        """Fall-back integrator gain per mode: ``gains``, ``gains_b`` on ``b_lo:b_hi`` when
        ``b_active``."""
        if not b_active or self.b_hi == self.b_lo:
            return self.gains
        g = self.gains.copy()
        g[self.b_lo:self.b_hi] = self.gains_b
        return g

    def set_external_m(self, external_m: np.ndarray, external_future_m: Optional[np.ndarray] = None) -> None:
        """Optional: the modal shape [m OPD RMS] that other correctors (the LODM's offloaded
        part, projected on the modes) add during the current frame, and (if known) the one they
        will add when this frame's command acts (frame k + d; default: the current one). Kept
        until set again. The current one enters the POL (``measurement + applied +
        external``); a predicted mode's command is the prediction minus the future one (the
        HODM supplies the rest). Without any call the predictor predicts ``turbulence -
        external``, which is consistent but sees the offload steps as unpredictable jumps on
        the offloaded modes (modal bench, steps every 8 frames: 12.8 nm against 2.5 nm without
        the second corrector; 11.0 nm told the current shape only; told the future one, see
        tests/test_control_laws.py::test_predictor_with_an_offloading_corrector)."""
        self._ext[:] = external_m
        self._ext_future[:] = external_m if external_future_m is None else external_future_m

    def step(self, measurement_m: np.ndarray, gain_scale: np.ndarray, b_active: bool,
             compensation: Optional[np.ndarray] = None) -> None:
        if compensation is not None:              # the loop's raw estimate -> the residual estimate
            measurement_m = compensation * measurement_m
        ptr = self._ptr
        applied = self._ring[ptr]
        pol = measurement_m + applied + self._ext
        self._hist[1:] = self._hist[:-1]
        self._hist[0] = pol
        if self.telemetry.push(pol, gain_scale, b_active):
            self._countdown = None
            if not bool(np.all((gain_scale == 0.0) | (gain_scale == 1.0))):
                self._handback_all()
        if self.gain_optimizer is not None:
            res = self.gain_optimizer.observe(pol, gain_scale, b_active)
            if res is not None:
                apply_optimized_gains(self, res.gains, gain_scale, b_active)
        g = self._fallback_gains(b_active) * gain_scale

        # fall-back integrator on every mode (overwritten on the predicted ones)
        if self.leak:
            self._a *= (1.0 - self.leak)
        self._a += g * measurement_m

        if self.qualified.any():
            # shadow integrator on the POL: what the integrator would measure now
            e_s = pol - self._shadow_ring[ptr]
            if self.leak:
                self._shadow_a *= (1.0 - self.leak)
            self._shadow_a += g * e_s
            self._shadow_ring[ptr] = self._shadow_a
            # guard: running mean square errors of the prediction made d frames ago for this
            # frame and of the shadow integrator (not during the d frames after a fit, whose
            # in-flight predictions came from other weights)
            if self._guard_hold > 0:
                self._guard_hold -= 1
            else:
                err = pol - self._pred_ring[ptr]
                al = self.guard_alpha
                self._e2 += al * (err * err - self._e2)
                self._e2_int += al * (e_s * e_s - self._e2_int)
                bad = self.predicted & ~(self._e2 <= self.guard_ratio * self._e2_int)   # also NaN
                good = self.qualified & ~self.predicted & (self.guard_ratio * self._e2 < self._e2_int)
                if bad.any():
                    self.predicted &= ~bad
                    self.n_guard_trips += int(bad.sum())
                if good.any():
                    self.predicted |= good
                    self.n_guard_returns += int(good.sum())
            pred = predict(self.weights, self._hist, self._work)
            self._pred_ring[ptr] = pred
            on = self.predicted & (gain_scale > 0)
            self._a[on] = pred[on] - self._ext_future[on]
        else:
            self._shadow_ring[ptr] = self._a      # the shadow follows the integrator until a fit
            self._shadow_a[:] = self._a
        self._ring[ptr] = self._a
        self._ptr = (ptr + 1) % self.delay_frames

        if self.telemetry.full:
            if self._countdown is None:
                self._countdown = 0
            if self._countdown > 0:
                self._countdown -= 1
            else:
                self._countdown = self.update_frames - 1
                self._fit(b_active)

    # ------------------------------------------------------------------ training
    def _handback_all(self) -> None:
        self.predicted[:] = False
        self.qualified[:] = False

    def _fit(self, b_active: bool) -> None:
        pol = self.telemetry.series()
        ctl = self.telemetry.controlled
        p, d = self.order, self.delay_frames
        n_pairs = pol.shape[0] - p - d + 1
        n_fit = int(0.8 * n_pairs)
        S_fit = lag_products(pol, p, d, 0, n_fit)
        S_val = lag_products(pol, p, d, n_fit, n_pairs)
        w_fit = solve_predictor(S_fit, self.regularisation)
        e_val2 = prediction_error2(S_val, w_fit, n_pairs - n_fit)
        w_all = solve_predictor(S_fit + S_val, self.regularisation)
        # the integrator's POL-domain error (its measured residual) at its current gains, from
        # the loop replayed on the same telemetry
        g_max = max_stable_gain(d, self.leak) * (1 - 1e-6)
        g = np.clip(self._fallback_gains(b_active), 1e-9, g_max)
        pg, fr, slope = _tapered_periodogram(pol)
        noise_var = _plateau_variance(pg, fr)
        e_int2 = np.sum(pg * rejection2(fr[None, :], g[:, None], d, self.leak), axis=1) + (slope / g) ** 2
        qual = np.isfinite(e_val2) & np.all(np.isfinite(w_all), axis=1)
        if ctl is not None:
            qual &= ctl
        ok = qual & (e_val2 < e_int2)
        if not self.qualified.any():               # the shadow starts from the actual commands
            self._shadow_ring[:] = self._ring
            self._shadow_a[:] = self._a
        self.weights = np.ascontiguousarray(w_all.T)
        self.qualified = qual
        self.predicted = ok
        self._e2 = np.where(qual, e_val2, 0.0)
        self._e2_int = np.where(qual, e_int2, 0.0)
        self._guard_hold = d
        self.n_fits += 1
        self.last_fit = {"e_val2_m2": e_val2, "e_int2_m2": e_int2, "noise_var_m2": noise_var,
                         "n_predicted": int(ok.sum())}
