"""Low-wind effect (LWE, SPEC section 5): petal, smooth and local-cooling OPD patterns.

All OPDs are achromatic, in metres, on the pupil grid (``optics/pupil.py``), applied at every
wavelength. Up to 3 modes at once (``lwe.modes``); the total is the sum of the modes.

Quadrants and spiders
---------------------
The 4 quadrants ``q = 0..3`` are hcipy's VLT segments (``pupil.segments``; UT3: 0 upper-left
(x < 0, y > 0, 27.7 % of the area), 1 upper-right (22.3 %), 2 lower-right, 3 lower-left). A pixel's
quadrant fractions are ``f_q = s_q / sum_q' s_q'`` (``s_q`` the supersampled segment transmission;
0 where no segment): 1 inside a quadrant, fractional only on the pixels a spider crosses, so every
pattern is sharp at the pupil sampling (one-pixel transition, no smoothing). The 4 spiders
``j = 0..3`` (:func:`vlt_spiders`, hcipy's UT3 geometry: 40 mm wide) run from near the central
obstruction to the edge towards 180, -90, 0 and 90 deg (left, bottom, right, top); spider ``j``
separates the two quadrants ``(qa, qb)``, ``qa < qb`` (:func:`spider_quadrants`: 0 -> (0, 3),
1 -> (2, 3), 2 -> (1, 2), 3 -> (0, 1)).

Petal mode (``kind: petal``)
----------------------------
``OPD(x) = sum_q f_q(x) [p_q + t_q (x - xbar_q) / sx_q + u_q (y - ybar_q) / sy_q]``, with
``xbar_q``, ``sx_q`` (``ybar_q``, ``sy_q``) the mean and standard deviation of x (y) over quadrant q
(weights ``s_q``). Coefficients [m]: ``p_q`` the quadrant's piston (OPD), ``t_q`` / ``u_q`` its tip /
tilt as OPD RMS over the quadrant (the ramps have zero mean and unit RMS on it). A piston ``p`` on one
quadrant is a step of exactly ``p`` across each of its two spiders and 0 on the other quadrants.

Smooth mode (``kind: smooth``)
------------------------------
The HODM's regularised least-squares fit of the same petal pattern (``GaussianDM.fit_commands``,
regularisation 1e-3, live actuators only): ``OPD = 2 IF c*``, ``c* = argmin |2 IF c - OPD_petal|_W^2 +
...``: what a loop that cannot see the discontinuities leaves on the mirror (in the HODM's range by
construction).

Local cooling (``kind: cooling``)
---------------------------------
Air cooled by a spider below ambient makes a phase step along it, decaying away from it. Model, for
a step ``s_j`` [m] across spider ``j`` (side ``qa`` minus side ``qb``):

    OPD_j(x) = (s_j / 2) [f_qa(x) - f_qb(x)] exp(-d_j(x) / w),

``d_j(x) = max(0, dist(x, spider j's centre line segment) - width_j / 2)`` the distance [m] from the
spider's edge, ``w = lwe.cooling_width_m`` the e-folding width [m]. At the spider's edge the two sides
are at +-s_j/2 (the configured discontinuity ``s_j``); at ``d = w`` the OPD is exp(-1) of its edge value.
``w = inf`` gives ``+-s_j/2`` on the whole of both quadrants: a petal piston pattern. Only the two
quadrants adjacent to a spider carry its pattern (the decay does not cross another spider). The default
width 0.2 m is a placeholder, not a measured value.

Time evolution
--------------
Each selected coefficient (quadrant x term in that order, quadrant-major; or spider) is an independent
stationary Gaussian process of RMS ``sigma = amplitude_m`` (``lwe.amplitude_m``, when set, for every
mode) and corner frequency ``f_c = correlation_hz``, ``w0 = 2 pi f_c``, of order
``lwe.temporal_order``:

* 1 (the default): first-order Gauss-Markov (Ornstein-Uhlenbeck), ``a' = -w0 a + noise``:
  autocorrelation ``R(tau) = sigma^2 exp(-w0 |tau|)``, one-sided PSD
  ``S(f) = (2 sigma^2 / (pi f_c)) / (1 + (f / f_c)^2)`` [m^2/Hz] (:func:`gauss_markov_psd`), falling as
  f^-2: a continuous but nowhere differentiable path. Sampled exactly at the frame step ``dt``:
  ``a_{k+1} = rho a_k + sigma sqrt(1 - rho^2) n_k``, ``rho = exp(-w0 dt)``, ``n_k ~ N(0, 1)``.
* 2: critically damped second order, ``a'' + 2 w0 a' + w0^2 a = noise`` (a double pole at f_c):
  ``R(tau) = sigma^2 (1 + w0 |tau|) exp(-w0 |tau|)``, ``S(f) = (4 sigma^2 / (pi f_c)) / (1 + (f / f_c)^2)^2``
  (:func:`second_order_psd`), falling as f^-4: a differentiable path (finite rate of change,
  RMS ``w0 sigma``). Sampled exactly at ``dt`` as the state ``(a, a' / w0)`` (stationary covariance
  ``sigma^2 I``): ``s_{k+1} = Phi s_k + L n_k``, ``Phi = exp(A dt)``, ``L L^T = sigma^2 I - Phi Phi^T sigma^2``
  (:func:`second_order_markov`).

Which is preferred: order 2. The LWE is the radiative cooling of the spiders and of the air next to
them, a thermal process: the temperature, hence the OPD, is an integral of heat flows and has a finite
rate of change, while the f^-2 tail of order 1 gives it power at all frequencies the loop cannot
follow (a random-walk-like path). The default stays 1 for the reproducibility of existing runs;
order 2 changes the LWE's time series only (not its maps, RMS or corner).

Both start stationary (``a_0 ~ N(0, sigma^2)``, and ``a'_0`` at its stationary spread): the LWE is at
full amplitude from the first frame. ``static: true``: the coefficients are fixed at
``amplitude_m x weights`` (weights default 1), deterministic (for tests: e.g. 100 nm of piston on one
quadrant).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, List, Optional, Sequence, Tuple

import numpy as np
import scipy.signal
import scipy.special

from ..config import LWE_MAX_MODES, LweConfig, LweModeConfig
from .fitting import fit_residual_m
from .modal_series import ModalSeries, n_samples
from .pupil import Pupil

#: Petal terms, in the order of each quadrant's coefficients.
TERMS = ("piston", "tip", "tilt")

# hcipy make_vlt_aperture (UT1-3) spider geometry [m]
_SPIDER_WIDTH_M = 0.040
_SPIDER_OFFSET_M = 0.4045
_SPIDER_OUTER_RADIUS_M = 4.2197
_ANGLE_BETWEEN_SPIDERS_DEG = 101.0

#: Regularisation of the smooth mode's HODM fit (relative Tikhonov, ``GaussianDM.fit_commands``).
SMOOTH_REGULARISATION = 1e-3


@dataclass(frozen=True)
class Spider:
    """A spider: centre line from ``start_m`` to ``end_m`` (x, y) [m], ``width_m`` wide."""

    start_m: Tuple[float, float]
    end_m: Tuple[float, float]
    width_m: float

    def distance_m(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Distance [m] of points (x, y) to the centre line segment."""
        a = np.asarray(self.start_m, dtype=np.float64)
        b = np.asarray(self.end_m, dtype=np.float64)
        d = b - a
        t = np.clip(((x - a[0]) * d[0] + (y - a[1]) * d[1]) / float(d @ d), 0.0, 1.0)
        return np.hypot(x - (a[0] + t * d[0]), y - (a[1] + t * d[1]))


def vlt_spiders() -> List[Spider]:
    """The 4 spiders of the VLT UT1-3 pupil (hcipy ``make_vlt_aperture`` geometry), order left, bottom,
    right, top (towards 180, -90, 0, 90 deg)."""
    r_in = _SPIDER_OFFSET_M / math.cos(math.radians(45.0 - (_ANGLE_BETWEEN_SPIDERS_DEG - 90.0) / 2.0))
    c = r_in * math.cos(math.pi / 4)
    R = _SPIDER_OUTER_RADIUS_M
    return [Spider((-c, -c), (-R, 0.0), _SPIDER_WIDTH_M), Spider((-c, -c), (0.0, -R), _SPIDER_WIDTH_M),
            Spider((c, c), (R, 0.0), _SPIDER_WIDTH_M), Spider((c, c), (0.0, R), _SPIDER_WIDTH_M)]


def quadrant_fractions(pupil: Pupil) -> np.ndarray:
    """``f_q`` (4, n_px**2): each pixel's share of each quadrant (sum 1 on the pupil, 0 off it)."""
    seg = np.asarray(pupil.segments, dtype=np.float64)
    if seg.shape[0] != 4 or not np.any(seg):
        raise ValueError("the pupil has no quadrant segments (use the VLT pupil of optics.pupil.make_pupil)")
    tot = seg.sum(axis=0)
    return np.divide(seg, tot, out=np.zeros_like(seg), where=tot > 0)


def spider_quadrants(pupil: Pupil, spiders: Optional[Sequence[Spider]] = None) -> List[Tuple[int, int]]:
    """The two quadrants ``(qa, qb)``, ``qa < qb``, each spider separates (from the pupil's segments)."""
    spiders = vlt_spiders() if spiders is None else spiders
    seg = np.asarray(pupil.segments)
    x, y = np.asarray(pupil.grid.x), np.asarray(pupil.grid.y)
    out = []
    for j, sp in enumerate(spiders):
        near = sp.distance_m(x, y) < 0.5 * sp.width_m + 1.5 * pupil.pixel_m
        counts = [int(np.count_nonzero(near & (seg[q] > 0))) for q in range(4)]
        qs = [q for q in range(4) if counts[q] >= 3]
        if len(qs) != 2:
            raise ValueError(f"spider {j}: borders quadrants {qs} (pixel counts {counts}), expected 2")
        out.append((qs[0], qs[1]))
    return out


def petal_basis(pupil: Pupil, quadrants: Sequence[int] = (0, 1, 2, 3),
                terms: Sequence[str] = ("piston",)) -> np.ndarray:
    """Petal maps (len(quadrants) x len(terms), n_px**2), quadrant-major: OPD per metre of coefficient."""
    frac = quadrant_fractions(pupil)
    seg = np.asarray(pupil.segments, dtype=np.float64)
    x, y = np.asarray(pupil.grid.x, dtype=np.float64), np.asarray(pupil.grid.y, dtype=np.float64)
    maps = []
    for q in quadrants:
        if q not in range(4):
            raise ValueError(f"quadrant {q}: one of 0..3")
        w = seg[q] / seg[q].sum()
        for t in terms:
            if t == "piston":
                maps.append(frac[q].copy())
            elif t in ("tip", "tilt"):
                u = x if t == "tip" else y
                m = float(w @ u)
                s = math.sqrt(float(w @ (u - m) ** 2))
                maps.append(frac[q] * (u - m) / s)
            else:
                raise ValueError(f"petal term {t!r}: one of {', '.join(TERMS)}")
    return np.array(maps)


def cooling_basis(pupil: Pupil, spiders: Sequence[int] = (0, 1, 2, 3), width_m: float = 0.2) -> np.ndarray:
    """Local-cooling maps (len(spiders), n_px**2): OPD per metre of step across each spider."""
    if not width_m > 0:
        raise ValueError(f"width_m={width_m}: the cooling-zone width must be > 0 m (inf: petal piston)")
    frac = quadrant_fractions(pupil)
    geo = vlt_spiders()
    sides = spider_quadrants(pupil, geo)
    x, y = np.asarray(pupil.grid.x, dtype=np.float64), np.asarray(pupil.grid.y, dtype=np.float64)
    maps = []
    for j in spiders:
        if j not in range(4):
            raise ValueError(f"spider {j}: one of 0..3")
        qa, qb = sides[j]
        d = np.maximum(geo[j].distance_m(x, y) - 0.5 * geo[j].width_m, 0.0)
        decay = np.ones_like(d) if math.isinf(width_m) else np.exp(-d / width_m)
        maps.append(0.5 * (frac[qa] - frac[qb]) * decay)
    return np.array(maps)


def smooth_basis(pupil: Pupil, hodm: Any, quadrants: Sequence[int] = (0, 1, 2, 3),
                 terms: Sequence[str] = ("piston",), regularisation: float = SMOOTH_REGULARISATION) -> np.ndarray:
    """The HODM's least-squares fits of the petal maps (same shape as :func:`petal_basis`)."""
    petal = petal_basis(pupil, quadrants, terms)
    cmd = hodm.fit_commands(petal, regularisation=regularisation)          # (k, n_act) surface per metre
    return np.asarray(hodm.opd_m(cmd), dtype=np.float64)


# --------------------------------------------------------------------------- random process
def gauss_markov(n: int, k: int, dt_s: float, rms_m: float, correlation_hz: float,
                 rng: np.random.Generator) -> np.ndarray:
    """``k`` independent stationary Gauss-Markov series of ``n`` samples at step ``dt_s`` (n, k) [m]."""
    if not correlation_hz > 0 or not dt_s > 0:
        raise ValueError(f"correlation_hz={correlation_hz}, dt_s={dt_s}: both must be > 0")
    rho = math.exp(-2.0 * math.pi * correlation_hz * dt_s)
    x0 = rms_m * rng.standard_normal(k)
    out = np.empty((n, k))
    out[0] = x0
    if n > 1:
        noise = rng.standard_normal((n - 1, k))
        out[1:] = scipy.signal.lfilter([rms_m * math.sqrt(1.0 - rho * rho)], [1.0, -rho], noise, axis=0,
                                       zi=(rho * x0)[None, :])[0]
    return out


def gauss_markov_psd(f_hz: np.ndarray, rms_m: float, correlation_hz: float) -> np.ndarray:
    """One-sided PSD [m^2/Hz] of the Gauss-Markov coefficient (integral over f >= 0: rms_m^2)."""
    f = np.asarray(f_hz, dtype=np.float64)
    return 2.0 * rms_m ** 2 / (math.pi * correlation_hz) / (1.0 + (f / correlation_hz) ** 2)


def second_order_markov(n: int, k: int, dt_s: float, rms_m: float, correlation_hz: float,
                        rng: np.random.Generator) -> np.ndarray:
    """``k`` independent stationary critically damped second-order series of ``n`` samples at step
    ``dt_s`` (n, k) [m]: exact sampling of ``a'' + 2 w0 a' + w0^2 a = noise``, ``w0 = 2 pi f_c``."""
    if not correlation_hz > 0 or not dt_s > 0:
        raise ValueError(f"correlation_hz={correlation_hz}, dt_s={dt_s}: both must be > 0")
    u = 2.0 * math.pi * correlation_hz * dt_s
    e = math.exp(-u)
    # transition of the state (a, a'/w0) over dt, and the covariance of the noise it picks up:
    # 4 int_0^u exp(-2t) [t^2, t(1-t); t(1-t), (1-t)^2] dt, via incomplete gammas (no cancellation at small u)
    phi = e * np.array([[1.0 + u, u], [-u, 1.0 - u]])
    i0, i1, i2 = 0.5 * scipy.special.gammainc(1, 2 * u), 0.25 * scipy.special.gammainc(2, 2 * u), \
        0.25 * scipy.special.gammainc(3, 2 * u)
    q = 4.0 * np.array([[i2, i1 - i2], [i1 - i2, i0 - 2 * i1 + i2]])
    chol = np.linalg.cholesky(q)
    state = rng.standard_normal((2, k))
    out = np.empty((n, k))
    out[0] = state[0]
    if n > 1:
        noise = chol @ rng.standard_normal((n - 1, 2, k))           # (n-1, 2, k)
        for i in range(1, n):
            state = phi @ state + noise[i - 1]
            out[i] = state[0]
    return rms_m * out


def second_order_psd(f_hz: np.ndarray, rms_m: float, correlation_hz: float) -> np.ndarray:
    """One-sided PSD [m^2/Hz] of the second-order coefficient (integral over f >= 0: rms_m^2)."""
    f = np.asarray(f_hz, dtype=np.float64)
    return 4.0 * rms_m ** 2 / (math.pi * correlation_hz) / (1.0 + (f / correlation_hz) ** 2) ** 2


def coefficient_series(order: int, n: int, k: int, dt_s: float, rms_m: float, correlation_hz: float,
                       rng: np.random.Generator) -> np.ndarray:
    """The random LWE coefficients (n, k) [m] of time model ``order`` (1 or 2, ``lwe.temporal_order``)."""
    if order == 1:
        return gauss_markov(n, k, dt_s, rms_m, correlation_hz, rng)
    if order == 2:
        return second_order_markov(n, k, dt_s, rms_m, correlation_hz, rng)
    raise ValueError(f"lwe.temporal_order={order!r}: 1 or 2")


def coefficient_psd(order: int, f_hz: np.ndarray, rms_m: float, correlation_hz: float) -> np.ndarray:
    """One-sided PSD [m^2/Hz] of a coefficient of time model ``order`` (1 or 2)."""
    if order == 1:
        return gauss_markov_psd(f_hz, rms_m, correlation_hz)
    if order == 2:
        return second_order_psd(f_hz, rms_m, correlation_hz)
    raise ValueError(f"lwe.temporal_order={order!r}: 1 or 2")


# --------------------------------------------------------------------------- the disturbance
def mode_basis(mode: LweModeConfig, pupil: Pupil, hodm: Any, cooling_width_m: float) -> np.ndarray:
    """Basis maps (k, n_px**2) of one ``lwe.modes`` entry."""
    kind = mode.kind
    if kind == "petal":
        return petal_basis(pupil, mode.quadrants, mode.terms)
    if kind == "smooth":
        if hodm is None:
            raise ValueError("the smooth LWE mode needs the HODM (its least-squares fit)")
        return smooth_basis(pupil, hodm, mode.quadrants, mode.terms)
    if kind == "cooling":
        return cooling_basis(pupil, mode.spiders, cooling_width_m)
    raise ValueError(f"lwe mode kind {kind!r}: one of petal, smooth, cooling")


class LowWindEffect(ModalSeries):
    """The sum of the LWE modes (a :class:`~ristretto_grid.optics.disturbances.Disturbance`).

    All modes in one :class:`ModalSeries` (their bases stacked, one product per frame): mode ``i``'s
    maps and coefficients are ``basis[mode_slices[i]]`` and ``coefficients_m[..., mode_slices[i]]``
    (a static mode's columns are constant in time; all static: a fixed pattern).
    """

    def __init__(self, bases: List[np.ndarray], coefficients: List[np.ndarray], dt_s: float, kinds: List[str]):
        if not bases:
            raise ValueError("LowWindEffect needs at least one mode")
        self.kinds = list(kinds)
        edges = np.cumsum([0] + [b.shape[0] for b in bases])
        self.mode_slices = [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]
        if all(c.ndim == 1 for c in coefficients):
            coef = np.concatenate(coefficients)
        else:
            n = max(c.shape[0] for c in coefficients if c.ndim == 2)
            coef = np.concatenate([np.broadcast_to(c, (n, c.size)) if c.ndim == 1 else c for c in coefficients], axis=1)
        super().__init__(np.concatenate(bases, axis=0), coef, dt_s, name="lwe")

    @classmethod
    def from_config(cls, lwe: LweConfig, pupil: Pupil, hodm: Any, duration_s: float, dt_s: float,
                    rng: np.random.Generator) -> "LowWindEffect":
        """From the ``lwe`` block; series over ``duration_s`` at step ``dt_s``.

        Mode ``i`` draws from its own child generator (seed ``i`` of 3 drawn from ``rng``), so a mode's
        realisation does not depend on the others.
        """
        modes = list(lwe.modes)
        if not 1 <= len(modes) <= LWE_MAX_MODES:
            raise ValueError(f"lwe.modes: 1 to {LWE_MAX_MODES} modes, got {len(modes)}")
        seeds = rng.integers(0, 2 ** 63 - 1, size=LWE_MAX_MODES)
        n = n_samples(duration_s, dt_s)
        bases, coefs = [], []
        for i, m in enumerate(modes):
            B = mode_basis(m, pupil, hodm, float(lwe.cooling_width_m))
            k = B.shape[0]
            amp = float(m.amplitude_m if lwe.amplitude_m is None else lwe.amplitude_m)   # lwe.amplitude_m: all modes
            if m.static:
                w = np.ones(k) if m.weights is None else np.asarray(m.weights, dtype=np.float64)
                if w.shape != (k,):
                    raise ValueError(f"lwe.modes[{i}]: {k} weights needed, got {w.size}")
                coefs.append(amp * w)
            else:
                coefs.append(coefficient_series(int(lwe.temporal_order), n, k, dt_s, amp, float(m.correlation_hz),
                                                np.random.default_rng(seeds[i])))
            bases.append(B)
        return cls(bases, coefs, dt_s, [m.kind for m in modes])

    def fit_residual(self, hodm: Any) -> ModalSeries:
        """What the HODM cannot fit of this LWE, as a series on the same time grid: the fit is linear,
        so the residual of ``sum_i a_i(t) B_i`` is ``sum_i a_i(t) (B_i - fit(B_i))`` (optics/fitting.py)."""
        series = ModalSeries(fit_residual_m(hodm, self.basis), self.coefficients_m, self.dt_s, name="lwe_fit_residual")
        return series
