"""Servo maths of the modal integrator, shared by the end-to-end control laws and the Fourier model.

A leaf module: numpy and scipy only, nothing from the package.

Loop convention (as :mod:`ristretto_grid.control.loop`): one frame = one sample at ``rate_hz``;
the modal state ``a_k = (1 - leak) a_{k-1} + g m_k`` computed from the measurement of frame k
acts from frame ``k + d`` (``d = delay_frames >= 1``). With ``z = exp(2 pi i f / rate)``:

    C(z) = g / (1 - (1 - leak) z^-1)                       (integrator)
    E(z) = 1 / (1 + C(z) z^-d)                            (rejection: residual / disturbance)
    H(z) = 1 - E(z) = C z^-d / (1 + C z^-d)               (noise -> correction)

The noise gain ``<|H|^2>`` over ``|f / rate| < 1/2`` is the sum of the squared impulse response
of ``H``. The closed-loop poles are the roots of ``z^d - (1 - leak) z^(d-1) + g``; without leak
the loop is stable for ``0 < g < 2 sin(pi / (2 (2d - 1)))`` (2 at d = 1, 1 at d = 2, 0.618 at
d = 3), which :func:`max_stable_gain` finds numerically (the tests hold the closed form).

The delay-free loop (``d = 0``, the ideal-predictor bound of the Fourier model) is
:class:`DelayCompensated`: ``E_0 = N / (N + g)``, ``N = 1 - (1 - leak) z^-1``, and
``<|H_0|^2> = (g / (1 + g))^2 / (1 - ((1 - leak) / (1 + g))^2)``.

Public API
----------
``rejection(f_hz, gain, delay_frames, leak=0, rate_hz=1)``   -> complex E (broadcast)
``rejection2(f_over_rate, gain, delay_frames, leak=0)``      -> |E|^2 in real arithmetic (broadcast)
``is_stable(gain, delay_frames, leak=0)``                    -> bool
``max_stable_gain(delay_frames, leak=0)``                    -> float
``noise_gain(gain, delay_frames, leak=0)``                   -> <|H|^2> (inf for an unstable loop)
``noise_gains(delay_frames, leak, gains)``                   -> array of noise gains (memoised)
``gain_grid(delay_frames, leak, gain_margin, n_grid)``       -> geometric grid up to g_max / margin
``Integrator(rate_hz, delay_frames, gain, leak)``            the loop as an object
``DelayCompensated(rate_hz, gain, leak)``                    the delay-free loop, same interface
``iir_coefficients(poles, zeros)``                          -> (A, B) polynomials in z^-1
``iir_closed_loop_poles(gain, poles, zeros, delay_frames)``  -> closed-loop poles of an IIR law
``iir_is_stable(gain, poles, zeros, delay_frames)``          -> bool
``IIRLaw(rate_hz, delay_frames, gain, poles, zeros)``        an IIR law, :class:`Integrator`'s interface

IIR laws
--------
``C(z) = g B(z^-1) / A(z^-1)``, ``A = prod_i (1 - p_i z^-1)``, ``B = prod_j (1 - z_j z^-1)``
(real poles ``p_i``, zeros ``z_j``): the command ``a_k = -sum_i A_i a_{k-i} + g sum_j B_j
m_{k-j}``. The integrator is ``poles = [1]``, the leaky integrator ``[1 - leak]``, the double
integrator ``[1, 1]`` with a zero (``C = g (1 - z_0 z^-1) / (1 - z^-1)^2``; stable with a delay
only with the zero). With the ``d``-frame delay the closed-loop poles are the roots in ``z`` of
``z^n (A(z^-1) + g z^-d B(z^-1))``, ``n`` its degree in ``z^-1``; the loop is stable when every
one lies strictly inside the unit circle. ``E = A / (A + g z^-d B)``, ``H = 1 - E``.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import Any, Tuple

import numpy as np
from scipy import signal

#: Samples of the impulse response summed by :func:`noise_gain`.
NOISE_GAIN_SAMPLES = 20000


def _poly(gain: float, delay_frames: int, leak: float) -> np.ndarray:
    """Coefficients of ``z^d - (1 - leak) z^(d-1) + g`` (also the denominator of ``H`` in ``z^-1``)."""
    d = int(delay_frames)
    p = np.zeros(d + 1)
    p[0] = 1.0
    p[1] -= (1.0 - leak)
    p[d] += gain
    return p


def rejection(f_hz: Any, gain: Any, delay_frames: int, leak: float = 0.0, rate_hz: float = 1.0) -> np.ndarray:
    """Rejection ``E(f) = N / (N + g z^-d)``, ``N = 1 - (1 - leak) z^-1``, ``z = exp(2 pi i f / rate_hz)``.

    ``f_hz`` and ``gain`` broadcast against each other (``rate_hz = 1``: ``f_hz`` is ``f / rate``).
    ``E(0) = 0`` without leak; the denominator vanishes only on the unit circle of an unstable loop.
    """
    ph = (-2 * np.pi * (1.0 / rate_hz)) * np.asarray(f_hz, dtype=float)
    zinv = np.cos(ph) + 1j * np.sin(ph)
    num = 1.0 - (1.0 - leak) * zinv
    zd = zinv
    for _ in range(int(delay_frames) - 1):
        zd = zd * zinv
    den = num + gain * zd
    with np.errstate(invalid="ignore", divide="ignore"):
        return num / den


def rejection2(f_over_rate: Any, gain: Any, delay_frames: int, leak: float = 0.0) -> np.ndarray:
    """``|E|^2`` in real arithmetic (broadcast like :func:`rejection`): with ``N = 1 - (1-leak)
    z^-1`` and ``Z = z^-d``, ``|E|^2 = |N|^2 / (|N|^2 + 2 g Re(N conj Z) + g^2)``."""
    w = 2 * np.pi * np.asarray(f_over_rate, dtype=float)
    c = 1.0 - leak
    n2 = 1.0 + c * c - 2.0 * c * np.cos(w)
    d = int(delay_frames)
    cross = np.cos(d * w) - c * np.cos((d - 1) * w)          # Re(N conj Z)
    g = np.asarray(gain, dtype=float)
    with np.errstate(invalid="ignore", divide="ignore"):
        return n2 / (n2 + 2.0 * g * cross + g * g)


def is_stable(gain: float, delay_frames: int, leak: float = 0.0) -> bool:
    """All closed-loop poles (roots of ``z^d - (1-leak) z^(d-1) + g``) strictly inside |z| = 1."""
    if gain <= 0:
        return gain == 0 and leak > 0
    return bool(np.max(np.abs(np.roots(_poly(gain, delay_frames, leak)))) < 1.0 - 1e-12)


@lru_cache(maxsize=64)
def max_stable_gain(delay_frames: int, leak: float = 0.0) -> float:
    """Largest integrator gain with a stable loop for a ``delay_frames`` delay (bisection on
    the pole radius, 1e-10 absolute); ``2 sin(pi / (2 (2d - 1)))`` without leak."""
    d = int(delay_frames)
    if d < 1:
        raise ValueError(f"delay_frames={delay_frames}: must be >= 1")
    lo, hi = 0.0, 2.0 + 2.0 * leak + 1e-9
    while is_stable(hi, d, leak):     # pragma: no cover - only for large leaks
        hi *= 2
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if is_stable(mid, d, leak):
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-10:
            break
    return lo


def noise_gain(gain: float, delay_frames: int, leak: float = 0.0) -> float:
    """``<|H|^2>``: the sum of the squares of the first :data:`NOISE_GAIN_SAMPLES` samples of the
    impulse response of ``H = g z^-d / (1 - (1-leak) z^-1 + g z^-d)``; inf for an unstable loop."""
    if not is_stable(gain, delay_frames, leak):
        return float("inf")
    d = int(delay_frames)
    b = np.zeros(d + 1)
    b[d] = gain
    imp = np.zeros(NOISE_GAIN_SAMPLES)
    imp[0] = 1.0
    h = signal.lfilter(b, _poly(gain, d, leak), imp)
    return float(np.sum(h * h))


@lru_cache(maxsize=64)
def _noise_gains(delay_frames: int, leak: float, gains: Tuple[float, ...]) -> np.ndarray:
    out = np.array([noise_gain(g, delay_frames, leak) for g in gains])
    out.setflags(write=False)
    return out


def noise_gains(delay_frames: int, leak: float, gains: Any) -> np.ndarray:
    """:func:`noise_gain` of each of ``gains`` (memoised on the tuple of gains; read-only)."""
    return _noise_gains(int(delay_frames), float(leak), tuple(float(g) for g in np.ravel(gains)))


def gain_grid(delay_frames: int, leak: float, gain_margin: float, n_grid: int,
              min_fraction: float = 1e-3) -> np.ndarray:
    """Geometric grid of candidate gains from ``min_fraction g_cap`` to ``g_cap = g_max / gain_margin``."""
    if gain_margin < 1.0:
        raise ValueError(f"gain_margin={gain_margin}: must be >= 1 (1 = at the stability limit)")
    g_cap = max_stable_gain(int(delay_frames), float(leak)) / float(gain_margin)
    if gain_margin == 1.0:
        g_cap *= 1.0 - 1e-6
    return np.geomspace(min_fraction * g_cap, g_cap, int(n_grid))


# ------------------------------------------------------------------------------ as objects
@dataclass(frozen=True)
class Integrator:
    """Integrator with leak and a pure delay of ``delay_frames`` frames at ``rate_hz``."""

    rate_hz: float
    delay_frames: int
    gain: float
    leak: float = 0.0

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def rejection(self, f_hz: np.ndarray) -> np.ndarray:
        """Rejection transfer ``E(f)`` (residual / disturbance)."""
        return rejection(f_hz, self.gain, self.delay_frames, self.leak, self.rate_hz)

    def closed_loop(self, f_hz: np.ndarray) -> np.ndarray:
        """``H(f) = 1 - E(f)``: the correction's response to a disturbance or a measurement error."""
        return 1.0 - self.rejection(f_hz)

    @cached_property
    def is_stable(self) -> bool:
        return is_stable(self.gain, self.delay_frames, self.leak)

    @cached_property
    def noise_gain(self) -> float:
        return noise_gain(self.gain, self.delay_frames, self.leak)


@dataclass(frozen=True)
class DelayCompensated:
    """Delay-free integrator (``d = 0``: a perfect ``d``-frame predictor), :class:`Integrator`'s interface."""

    rate_hz: float
    gain: float
    leak: float = 0.0
    delay_frames: int = 0

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def rejection(self, f_hz: np.ndarray) -> np.ndarray:
        """``E_0 = N / (N + g)``, ``N = 1 - (1 - leak) z^-1``."""
        zinv = np.exp(-2j * np.pi * self.period_s * np.asarray(f_hz, dtype=float))
        num = 1.0 - (1.0 - self.leak) * zinv
        return num / (num + self.gain)

    def closed_loop(self, f_hz: np.ndarray) -> np.ndarray:
        return 1.0 - self.rejection(f_hz)

    @property
    def is_stable(self) -> bool:
        return self.gain > 0

    @cached_property
    def noise_gain(self) -> float:
        """``(g / (1 + g))^2 / (1 - ((1 - leak) / (1 + g))^2)`` (the AR(1) variance)."""
        g = self.gain
        rho = (1.0 - self.leak) / (1.0 + g)
        return float((g / (1.0 + g)) ** 2 / (1.0 - rho ** 2))


# ------------------------------------------------------------------------------ IIR laws
def iir_coefficients(poles: Any, zeros: Any) -> Tuple[np.ndarray, np.ndarray]:
    """``(A, B)``: the coefficients of ``prod (1 - p_i z^-1)`` and ``prod (1 - z_j z^-1)`` in
    increasing powers of ``z^-1`` (``A[0] = B[0] = 1``)."""
    return (np.atleast_1d(np.poly(np.asarray(poles, dtype=float))).astype(float),
            np.atleast_1d(np.poly(np.asarray(zeros, dtype=float))).astype(float))


def _iir_characteristic(gain: float, poles: Any, zeros: Any, delay_frames: int) -> np.ndarray:
    """``A(q) + g q^d B(q)`` in increasing powers of ``q = z^-1`` (so, read as decreasing powers
    of ``z``, the polynomial whose roots are the closed-loop poles)."""
    A, B = iir_coefficients(poles, zeros)
    d = int(delay_frames)
    p = np.zeros(max(A.size, d + B.size))
    p[:A.size] += A
    p[d:d + B.size] += float(gain) * B
    return p


def iir_closed_loop_poles(gain: float, poles: Any, zeros: Any, delay_frames: int) -> np.ndarray:
    """Closed-loop poles (complex) of the IIR law ``g B / A`` with a ``delay_frames`` delay."""
    return np.roots(_iir_characteristic(gain, poles, zeros, delay_frames))


def iir_is_stable(gain: float, poles: Any, zeros: Any, delay_frames: int) -> bool:
    """Every closed-loop pole strictly inside ``|z| = 1`` (a pole on the circle, e.g. a lone
    integrator at gain 0, is not stable)."""
    z = iir_closed_loop_poles(gain, poles, zeros, delay_frames)
    return bool(z.size == 0 or np.max(np.abs(z)) < 1.0 - 1e-12)


@dataclass(frozen=True)
class IIRLaw:
    """The IIR law ``g B / A`` (module docstring) with a ``delay_frames`` delay at ``rate_hz``."""

    rate_hz: float
    delay_frames: int
    gain: float
    poles: Tuple[float, ...] = (1.0,)
    zeros: Tuple[float, ...] = ()

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    def rejection(self, f_hz: np.ndarray) -> np.ndarray:
        """``E = A / (A + g z^-d B)`` at ``z = exp(2 pi i f / rate_hz)``."""
        A, B = iir_coefficients(self.poles, self.zeros)
        q = np.exp(-2j * np.pi * self.period_s * np.asarray(f_hz, dtype=float))
        a = np.polynomial.polynomial.polyval(q, A)
        b = np.polynomial.polynomial.polyval(q, B)
        with np.errstate(invalid="ignore", divide="ignore"):
            return a / (a + self.gain * q ** int(self.delay_frames) * b)

    def closed_loop(self, f_hz: np.ndarray) -> np.ndarray:
        return 1.0 - self.rejection(f_hz)

    @cached_property
    def is_stable(self) -> bool:
        return iir_is_stable(self.gain, self.poles, self.zeros, self.delay_frames)

    @cached_property
    def noise_gain(self) -> float:
        """``<|H|^2>``: the sum of the squared impulse response of ``g z^-d B / (A + g z^-d B)``
        (:data:`NOISE_GAIN_SAMPLES` samples); inf for an unstable loop."""
        if not self.is_stable:
            return float("inf")
        _, B = iir_coefficients(self.poles, self.zeros)
        d = int(self.delay_frames)
        b = np.zeros(d + B.size)
        b[d:] = self.gain * B
        imp = np.zeros(NOISE_GAIN_SAMPLES)
        imp[0] = 1.0
        h = signal.lfilter(b, _iir_characteristic(self.gain, self.poles, self.zeros, d), imp)
        return float(np.sum(h * h))
