"""Modal bases on the pupil: the HODM Karhunen-Loeve (KL) basis, petal modes, low-order filter.

Conventions
-----------
* Inner product on the pupil: ``<a, b> = (1/N) sum_px w a b`` with ``w`` the pupil
  transmission (``pupil.transmission``, grey on the edges) and ``N = sum_px w``. A mode is
  *unit RMS* when ``<m, m> = 1``; modes of a basis are orthonormal: ``<m_i, m_j> = delta_ij``.
* Modes are dimensionless OPD shapes; a modal coefficient is in metres of OPD RMS over the
  pupil, so the OPD of coefficients ``a`` is ``sum_i a_i m_i`` [m] and the coefficient of an
  OPD map is ``a_i = <m_i, opd>``.
* ``m2c`` (n_act x n_modes) maps modal OPD coefficients [m] to HODM SURFACE commands [m]:
  ``2 IF @ (m2c @ a) = sum_i a_i m_i`` (the DM OPD is twice its surface, see ``optics.dm``).
* ``variances``: the von Karman variance of each KL coefficient, as phase [rad^2] at the
  wavelength r0 refers to, for r0 = 1 m and the basis' outer scale L0 (the variances scale
  exactly as r0^(-5/3)); :meth:`KLBasis.opd_variances_m2` converts to OPD [m^2].

KL construction (double diagonalisation, ``kl_basis``)
------------------------------------------------------
1. Geometric covariance ``G = IF^T W IF`` (IF: surface influence functions, W = diag(w));
   eigen-decomposition ``G = U S U^T`` and whitening ``B = sqrt(N) U S^(-1/2)`` (eigenvalues
   below ``rcond x max`` dropped): the maps ``IF B`` are orthonormal on the pupil.
2. Statistical covariance of the least-squares DM projection of von Karman turbulence in the
   whitened coordinates, ``Cz = B^T (IF^T W C_phi W IF) B / N^2``. The pixel covariance
   ``C_phi`` (point samples of the von Karman covariance function, L0) is stationary, so
   ``C_phi @ X`` is a linear convolution done by FFT on a 2 n_px padded grid, one actuator
   column at a time in chunks: no dense n_px^2 x n_px^2 matrix.
3. Piston removed in DM space: the whitened coefficients of the LS fit of piston (and, with
   ``petal=True``, of the 3 petal modes) are projected out (orthogonal complement by QR), so
   every KL mode has an exactly zero weighted mean on the pupil.
4. Diagonalise ``Cz`` on the complement, sort by decreasing variance, keep ``n_modes``.
   With ``petal=True`` the 3 DM-fitted petal modes (diagonalised within their own subspace)
   are appended after the ``n_modes`` KL modes (``n_petal = 3``; the basis then has
   ``n_modes + 3`` orthonormal modes and the KL modes are orthogonal to the petal ones).

Dead HODM actuators (``hodm.dead``) are excluded: the construction runs on the live actuators'
columns only, so every mode has an exactly zero command (``m2c`` row) on a dead actuator and the
basis spans what the live actuators can do (the reconstructors built on it then never use them).

The basis is cached on disk (``ristretto_grid.cache``) under a hash of everything it
depends on (pupil transmission, DM identity - with the dead set when there is one -, n_modes, L0,
petal, rcond, method version).
"""
from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass
from typing import Any, Dict

import numpy as np
import scipy.fft
import scipy.linalg
import scipy.special

from ..cache import cached_arrays, key_of
from ..config import as_structured, compose
from .dm import HODM
from .pupil import Pupil, make_pupil

#: Version of the KL construction (part of the cache key).
KL_METHOD_VERSION = 1

_VK_CONST = (24.0 / 5.0 * scipy.special.gamma(6.0 / 5.0)) ** (5.0 / 6.0) \
    * scipy.special.gamma(11.0 / 6.0) / (2.0 ** (5.0 / 6.0) * np.pi ** (8.0 / 3.0))


def von_karman_covariance(r_m: np.ndarray, r0_m: float, outer_scale_m: float) -> np.ndarray:
    """Von Karman phase covariance C(r) [rad^2] at separation ``r_m`` [m].

    ``C(r) = c (L0/r0)^(5/3) u^(5/6) K_5/6(u)``, ``u = 2 pi r / L0``,
    ``c = (24/5 Gamma(6/5))^(5/6) Gamma(11/6) / (2^(5/6) pi^(8/3))``; the structure function
    ``2 (C(0) - C(r))`` tends to ``6.88 (r/r0)^(5/3)`` for r << L0.
    """
    r = np.asarray(r_m, dtype=np.float64)
    scale = _VK_CONST * (outer_scale_m / r0_m) ** (5.0 / 3.0)
    u = 2.0 * np.pi * r / outer_scale_m
    out = np.empty_like(u)
    small = u < 1e-10
    out[~small] = u[~small] ** (5.0 / 6.0) * scipy.special.kv(5.0 / 6.0, u[~small])
    out[small] = scipy.special.gamma(5.0 / 6.0) * 2.0 ** (-1.0 / 6.0)
    return scale * out


def _kernel_spectrum(n_px: int, pixel_m: float, outer_scale_m: float) -> np.ndarray:
    """rfft2 of the von Karman covariance (r0 = 1 m) on the 2 n_px periodic lag grid."""
    m = 2 * n_px
    lag = np.arange(m)
    lag = np.where(lag < n_px, lag, lag - m) * pixel_m
    r = np.hypot(lag[:, None], lag[None, :])
    return scipy.fft.rfft2(von_karman_covariance(r, 1.0, outer_scale_m)).real


def _apply_covariance(maps: np.ndarray, kspec: np.ndarray, n_px: int) -> np.ndarray:
    """``C_phi @ x`` for each (n_px, n_px) map of ``maps`` (k, n_px, n_px): FFT convolution."""
    m = 2 * n_px
    pad = np.zeros((maps.shape[0], m, m))
    pad[:, :n_px, :n_px] = maps
    spec = scipy.fft.rfft2(pad, workers=-1)
    spec *= kspec
    return scipy.fft.irfft2(spec, s=(m, m), workers=-1)[:, :n_px, :n_px]


def _weights(pupil: Pupil) -> np.ndarray:
    return np.asarray(pupil.transmission, dtype=np.float64)


def _pupil_hash(pupil: Pupil) -> str:
    h = hashlib.sha256(np.ascontiguousarray(pupil.transmission, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(pupil.segments, dtype="<f8").tobytes())
    return h.hexdigest()[:20]


@dataclass(frozen=True, eq=False)
class KLBasis:
    """An orthonormal modal basis of the HODM (see the module docstring for conventions).

    Attributes
    ----------
    modes : (n_modes, n_px**2) float32
        Unit-RMS OPD shapes (KL modes, then ``n_petal`` petal modes when requested).
    m2c : (n_act, n_modes)
        Modal OPD coefficient [m] -> HODM surface command [m].
    variances : (n_modes,) float64
        Von Karman coefficient variances [rad^2] for r0 = 1 m (KL part decreasing).
    weights : (n_px**2,) float64
        Pupil weights w of the inner product (pupil transmission).
    """

    modes: np.ndarray
    m2c: np.ndarray
    variances: np.ndarray
    weights: np.ndarray
    n_petal: int
    outer_scale_m: float
    key: str
    build_s: float = 0.0      # wall time of the build [s] (0 when loaded from the disk cache)

    @property
    def cache_key(self) -> str:
        """Cache key of the basis (hash of its inputs; same as ``key``)."""
        return self.key

    @property
    def n_modes(self) -> int:
        return int(self.modes.shape[0])

    @property
    def petal_slice(self) -> slice:
        """Indices of the petal modes (empty when there are none)."""
        return slice(self.n_modes - self.n_petal, self.n_modes)

    def coefficients(self, opd_m: np.ndarray) -> np.ndarray:
        """Modal coefficients [m RMS] ``<m_i, opd>`` of an OPD map (n_px**2,) or maps (k, n_px**2)."""
        wn = self.weights / self.weights.sum()
        x = (np.asarray(opd_m) * wn).astype(self.modes.dtype, copy=False)   # no float64 copy of modes
        return x @ self.modes.T

    def commands(self, coefficients_m: np.ndarray) -> np.ndarray:
        """HODM surface commands [m] of modal coefficients [m RMS]."""
        return self.m2c @ coefficients_m

    def opd_variances_m2(self, r0_m: float, wavelength_m: float = 500e-9) -> np.ndarray:
        """Von Karman OPD variances [m^2] of the coefficients for r0 [m] given at ``wavelength_m``."""
        return self.variances * r0_m ** (-5.0 / 3.0) * (wavelength_m / (2.0 * np.pi)) ** 2


def _build_kl(pupil: Pupil, hodm: Any, n_modes: int, outer_scale_m: float, petal: bool,
              rcond: float, chunk: int = 96) -> Dict[str, np.ndarray]:
    """The KL arrays in float64 (double diagonalisation; see the module docstring)."""
    w = _weights(pupil)
    N = float(w.sum())
    n = pupil.n_px
    F = hodm.influence.astype(np.float64).tocsc()              # (n_px^2, n_act), surface IFs
    G = hodm.geometric_covariance
    dead = np.asarray(getattr(hodm, "dead", ()), dtype=np.int64)
    if dead.size:                                              # live actuators' columns only
        live = np.ones(F.shape[1], dtype=bool)
        live[dead] = False
        F = F[:, np.nonzero(live)[0]].tocsc()
        G = G[np.ix_(live, live)]
    WF = F.multiply(w[:, None]).tocsc()

    # (1) geometric covariance and whitening
    s, U = scipy.linalg.eigh(G)
    keep = s > rcond * s.max()
    B = U[:, keep] * (np.sqrt(N) / np.sqrt(s[keep]))           # (n_act, k)
    del U

    # (2) H = IF^T W C_phi W IF by FFT convolution, chunk of actuators at a time
    kspec = _kernel_spectrum(n, pupil.pixel_m, outer_scale_m)
    n_act = F.shape[1]
    H = np.empty((n_act, n_act))
    for j0 in range(0, n_act, chunk):
        j1 = min(j0 + chunk, n_act)
        X = WF[:, j0:j1].T.toarray().reshape(j1 - j0, n, n)
        Y = _apply_covariance(X, kspec, n).reshape(j1 - j0, n * n)
        H[:, j0:j1] = (WF.T @ Y.T)
    H = 0.5 * (H + H.T)
    Cz = B.T @ H @ B / N ** 2
    del H

    # (3) piston (and petal) directions in whitened DM space, projected out
    cons = [np.ones(n * n)]
    if petal:
        cons.extend(list(petal_modes(pupil).astype(np.float64)))
    cons = np.array(cons)                                      # (q, n_px^2)
    Zc = (B.T @ (WF.T @ cons.T)) / N                           # (k, q) LS-fit coefficients
    Q, _ = np.linalg.qr(Zc, mode="complete")
    q = Zc.shape[1]
    P = Q[:, q:]                                               # orthonormal complement
    n_avail = P.shape[1]
    if n_modes > n_avail:
        raise ValueError(f"n_modes={n_modes}: the DM has only {n_avail} piston-free "
                         f"well-conditioned directions ({F.shape[1]} live actuators)")

    # (4) diagonalise, sort by decreasing variance, keep n_modes
    lam, V = scipy.linalg.eigh(P.T @ Cz @ P)
    order = np.argsort(lam)[::-1][:n_modes]
    Z = P @ V[:, order]
    variances = lam[order]
    if petal:
        Qp = Q[:, 1:q]                                         # petal span minus piston
        lp, Vp = scipy.linalg.eigh(Qp.T @ Cz @ Qp)
        op = np.argsort(lp)[::-1]
        Z = np.concatenate([Z, Qp @ Vp[:, op]], axis=1)
        variances = np.concatenate([variances, lp[op]])
    C = B @ Z                                                  # (n_act, n_tot): surface x 2 / unit
    Fr = F.tocsr()
    modes = np.empty((C.shape[1], n * n))                      # OPD shapes = 2 IF (C / 2)
    for j0 in range(0, C.shape[1], chunk):                     # chunked: cache-friendly transpose
        modes[j0:j0 + chunk] = (Fr @ C[:, j0:j0 + chunk]).T
    if dead.size:                                              # zero commands on the dead actuators
        Cf = np.zeros((hodm.n_act, C.shape[1]))
        Cf[live] = C
        C = Cf
    return {"modes": modes, "m2c": C / 2.0, "variances": variances,
            "n_petal": np.array(3 if petal else 0)}


def kl_basis(pupil: Pupil, hodm: Any, n_modes: int, outer_scale_m: float = 20.0, petal: bool = False,
             rcond: float = 1e-6, dtype: Any = np.float32, cache: bool = True) -> KLBasis:
    """The KL basis of ``hodm`` on ``pupil`` (von Karman, ``outer_scale_m``, piston removed).

    ``n_modes`` KL modes ordered by decreasing variance (plus 3 petal modes appended when
    ``petal``). Built in float64, stored as ``dtype``; cached on disk unless ``cache=False``.
    """
    if n_modes < 1:
        raise ValueError(f"n_modes={n_modes}: at least 1")
    if outer_scale_m <= 0:
        raise ValueError(f"outer_scale_m={outer_scale_m}: must be > 0")
    dtype = np.dtype(dtype)
    inputs = {"method": KL_METHOD_VERSION, "pupil": _pupil_hash(pupil), "n_px": pupil.n_px,
              "dm": hodm.identity(), "n_modes": int(n_modes), "outer_scale_m": float(outer_scale_m),
              "petal": bool(petal), "rcond": float(rcond), "dtype": dtype.str}

    built = {"s": 0.0}

    def build() -> Dict[str, np.ndarray]:
        t0 = time.perf_counter()
        a = _build_kl(pupil, hodm, int(n_modes), float(outer_scale_m), bool(petal), float(rcond))
        a["modes"] = a["modes"].astype(dtype)
        a["m2c"] = a["m2c"].astype(dtype)
        built["s"] = time.perf_counter() - t0
        return a

    arr = cached_arrays("kl", inputs, build, enabled=cache)
    return KLBasis(modes=arr["modes"], m2c=arr["m2c"], variances=np.asarray(arr["variances"], dtype=np.float64),
                   weights=_weights(pupil), n_petal=int(arr["n_petal"]), outer_scale_m=float(outer_scale_m),
                   key=key_of("kl", inputs), build_s=built["s"])


# --------------------------------------------------------------------------- petal modes
def petal_modes(pupil: Pupil) -> np.ndarray:
    """The 3 orthonormal petal modes (4 quadrant pistons, global piston removed), (3, n_px**2).

    Each quadrant piston is 1 on its quadrant (fractional on pixels shared across a spider:
    segment transmission / pupil transmission); modes are unit RMS and orthonormal on the
    pupil (weights w), obtained by diagonalising the 4 x 4 Gram matrix of the piston-removed
    quadrant pistons (the null direction, the global piston, dropped).
    """
    w = _weights(pupil)
    seg = np.asarray(pupil.segments, dtype=np.float64)
    if seg.shape[0] != 4 or not np.any(seg):
        raise ValueError("the pupil has no quadrant segments (use the VLT pupil)")
    N = w.sum()
    maps = np.divide(seg, w, out=np.zeros_like(seg), where=w > 0)
    maps -= ((maps * w).sum(axis=1) / N)[:, None]
    gram = (maps * w) @ maps.T / N
    lam, V = np.linalg.eigh(gram)
    keep = np.argsort(lam)[::-1][:3]
    return (V[:, keep] / np.sqrt(lam[keep])).T @ maps


# --------------------------------------------------------------------------- low-order filter
class LowOrderFilter:
    """The part of a phase/OPD map within ``cycles`` cycles per pupil (|f| <= cycles / D).

    FFT-based: the piston-removed, pupil-weighted map ``w (phi - <phi>)`` is zero-padded to
    ``padding x n_px``, its spectrum cut to the disc |f| <= cycles / D, and transformed back.
    This is the field whose far-field intensity (small-phase regime) is the halo within
    ``cycles`` lambda/D. :meth:`rms` is its RMS normalised on the pupil,
    ``sqrt(sum |low|^2 / sum w^2)`` (the full padded grid: Parseval; for cycles -> infinity it
    is the piston-removed RMS of the map). Same units as the input.
    """

    def __init__(self, pupil: Pupil, cycles: float = 3.0, padding: int = 2):
        self.n_px = pupil.n_px
        self.cycles = float(cycles)
        self.m = int(padding) * self.n_px
        self.weights = _weights(pupil)
        self._wn = self.weights / self.weights.sum()
        self._w2 = float(np.sum(self.weights ** 2))
        f = np.fft.fftfreq(self.m, pupil.pixel_m)
        fr = np.fft.rfftfreq(self.m, pupil.pixel_m)
        self.mask = (f[:, None] ** 2 + fr[None, :] ** 2) <= (self.cycles / pupil.diameter_m) ** 2 * (1 + 1e-12)
        # direct DFT at the few frequencies of the disc, for rms() of one map (Parseval):
        # sum_x |low(x)|^2 = (1 / m^2) sum_{k in disc} |X_k|^2, X_k = sum_x x(x) exp(-2 pi i k.x / m)
        k = np.arange(self.m)[np.abs(f) <= self.cycles / pupil.diameter_m * (1 + 1e-12)]
        kk = np.where(k > self.m // 2, k - self.m, k)
        self._disc = (f[k][:, None] ** 2 + f[k][None, :] ** 2) <= (self.cycles / pupil.diameter_m) ** 2 * (1 + 1e-12)
        x = np.arange(self.n_px)
        self._dft = np.exp(-2j * np.pi * np.outer(kk, x) / self.m)        # (n_k, n_px)
        self._dft_t = np.ascontiguousarray(self._dft.T)

    def _low_padded(self, phase: np.ndarray) -> np.ndarray:
        p = np.asarray(phase, dtype=np.float64)
        p2 = p.reshape(-1, self.n_px * self.n_px)
        x = (p2 - (p2 @ self._wn)[:, None]) * self.weights
        pad = np.zeros((p2.shape[0], self.m, self.m))
        pad[:, :self.n_px, :self.n_px] = x.reshape(-1, self.n_px, self.n_px)
        spec = scipy.fft.rfft2(pad)
        spec *= self.mask
        return scipy.fft.irfft2(spec, s=(self.m, self.m))

    def __call__(self, phase: np.ndarray) -> np.ndarray:
        """Low-order part (weighted field ``w x phi`` low-passed) on the pupil grid, same shape."""
        low = self._low_padded(phase)[:, :self.n_px, :self.n_px]
        return low.reshape(np.shape(phase))

    def rms(self, phase: np.ndarray) -> np.ndarray:
        """RMS of the low-order part (scalar for one map, (k,) for k maps).

        One map: the spectrum is evaluated only at the disc's frequencies by a separable DFT
        (two small matrix products, ~30x cheaper than the padded FFT at 120 px; the same
        number to rounding, ``tests/test_modes.py``)."""
        if np.ndim(phase) == 1:
            p = np.asarray(phase, dtype=np.float64)
            x = ((p - p @ self._wn) * self.weights).reshape(self.n_px, self.n_px)
            X = self._dft @ (x @ self._dft_t)                      # (n_k, n_k): rows ky, columns kx
            s2 = float(np.sum(np.abs(X[self._disc]) ** 2)) / (self.m * self.m)
            return math.sqrt(s2 / self._w2)
        low = self._low_padded(phase)
        r = np.sqrt(np.sum(low ** 2, axis=(1, 2)) / self._w2)
        return r[0] if np.ndim(phase) == 1 else r


def low_order_filter(pupil: Pupil, cycles: float = 3.0) -> LowOrderFilter:
    """The low-order filter |f| <= ``cycles`` / D of ``pupil`` (see :class:`LowOrderFilter`)."""
    return LowOrderFilter(pupil, cycles)


# --------------------------------------------------------------------------- benchmarks
def bench_kl(fidelity: str = "paper", cache: bool = False) -> float:
    """Wall time [s] of the KL calibration at a fidelity level (``conf/fidelity/<name>.yaml``)."""
    cfg = as_structured(compose([f"fidelity={fidelity}"]))
    t0 = time.perf_counter()
    pupil = make_pupil(int(cfg.fidelity.pupil_px))
    hodm = HODM.from_config(cfg.dm, cfg.fidelity, pupil, cfg.xao.rate_hz)
    kl_basis(pupil, hodm, int(cfg.fidelity.n_modes), float(cfg.atmosphere.outer_scale_m), cache=cache)
    return time.perf_counter() - t0
