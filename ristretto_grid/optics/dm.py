"""Deformable mirrors (SPEC section 2): the MEMS HODM and the ALPAO 97 LODM.

Physical conventions
--------------------
* Commands and positions are actuator strokes in metres of MIRROR SURFACE, relative to the
  mid-stroke bias (0 = bias). The OPD a DM adds to the beam is ``2 x surface`` (reflection
  at normal incidence); :meth:`GaussianDM.opd_m` returns that OPD [m].
* Geometry: ``n_across`` x ``n_across`` actuators on a square grid of pitch
  ``pitch_m = D / (n_across - 1)``: the outer rows/columns of actuator centres lie on the
  pupil edge (41 across an 8 m pupil -> 0.2 m pitch, 40 pitches across the pupil, DM
  cut-off 20 cycles per pupil). Actuator positions follow hcipy's BMC convention
  (``make_actuator_positions``); the device index of actuator (ix, iy) is ``iy * n_across + ix``
  (x fastest, the hcipy field order). A command vector holds the *active* actuators only, in
  device order (``dm.active`` are their device indices).
* Influence function (IF): a Gaussian of peak 1 whose value at the nearest-neighbour actuator
  is ``coupling`` (hcipy's ``crosstalk`` definition: sigma = pitch / sqrt(-2 ln coupling)),
  sampled at the pupil-pixel centres and truncated at ``cutoff_pitch`` pitches along x and along
  y (IF value there <= coupling**(cutoff_pitch**2), 4e-8 for the defaults). The IF is written
  as a separable product g(x - x_a) g(y - y_a), which lets :meth:`opd_m` evaluate the mirror
  as ``Gy @ C @ Gx.T`` (two small dense products, C the 2-D command grid); the same IFs are
  also kept as a scipy CSR float32 matrix ``influence`` (n_px**2 x n_act, surface per unit
  command) for calibration and fitting. Both give the same mirror to float32 rounding; the
  separable form is the cheaper one (``bench_dm``; docs/findings/loop-config.md).
* Active actuators (HODM): those whose IF puts at least ``min_illumination`` of its volume
  on the pupil (weights = pupil transmission). The default 0.1 keeps those centred up to about
  one pitch outside the pupil edge (and not hidden behind the central obstruction), 1340 of
  41 x 41 at quick fidelity, and fits the rim as well as the interior; 0.3 keeps 1284 and fits
  the rim several times worse (tests/test_rim_fit.py), which pushes the unmodulated pyramid
  R-WFS out of its linear range there (docs/findings/rwfs-lock.md). LODM: the 97 actuators of
  the ALPAO 97 inside the circle of radius ``(n_across - 1) / 2 + 0.4`` pitches (11 across -> 97).
* Stroke: positions are limited to ``+-stroke_m / 2`` around the bias; every
  :meth:`HODM.step` / :meth:`LODM.step` clips the command and records the number of clipped
  (live) actuators in ``n_clipped``. Dead actuators (device indices; those outside the active
  set are ignored) are held at ``dead_value_m`` (surface, default 0) whatever the command, from
  construction and after :meth:`reset`.
* Dead actuators: the configured list (``dm.dead_actuators``) plus ``n_dead_random`` drawn without
  replacement (``numpy.random.default_rng(dead_seed)``) among the active actuators whose centre lies
  on an illuminated pupil pixel (transmission > 0.5 at the nearest pixel centre) and not already
  listed. ``dead_device`` holds the device indices in effect (sorted), ``dead`` their command-vector
  indices. They are excluded from every fit (:meth:`GaussianDM.fit_commands`,
  :meth:`GaussianDM.projection_from`: their columns are removed and their commands returned as 0)
  and from the KL basis (``optics/modes.py``); :meth:`GaussianDM.identity` then includes the dead
  set, so the artefacts built on the IFs are cached under their own key.
* HODM dynamics (optional): each actuator is a 2nd-order system
  ``x'' + 2 zeta w x' + w^2 x = w^2 u`` (w = 2 pi f_res) driven by a command held constant
  over the step (zero-order hold), discretised exactly with the matrix exponential of the
  state matrix for the step length, hence unconditionally stable at any frame rate; the
  position reported is the one at the end of the step. Default: infinite bandwidth
  (position = clipped command).
* LODM rise time: linear. When the command (target) changes, the mirror moves in a
  straight line from its position at that moment to the new target, reaching it
  ``rise_time_s`` later; :meth:`LODM.step` sets the command (a command equal to the current
  target does not restart the ramp) and advances the time by ``dt_s``; the position reported
  is the one at the end of the step.
* Per-frame methods (:meth:`GaussianDM.opd_m`, ``step``) reuse internal buffers: one DM
  object serves one thread.
* Fitting (:meth:`GaussianDM.fit_commands`): regularised least squares on the pupil,
  ``min_c sum_px w (2 IF c - opd)^2 + 4 lam |c|^2`` with ``lam = regularisation x mean(diag G)``
  and ``G = IF^T W IF`` (W = pupil transmission).
"""
from __future__ import annotations

import hashlib
import time
from typing import Any, Dict, Iterable, Optional, Sequence

import hcipy
import numpy as np
import scipy.linalg
import scipy.sparse

from ..config import DMConfig, FidelityConfig
from .pupil import Pupil, make_pupil

#: Version of the DM model; part of the cache keys of everything built on the IFs.
DM_MODEL_VERSION = 1


def _gauss_sigma(pitch_m: float, coupling: float) -> float:
    if not 0.0 < coupling < 1.0:
        raise ValueError(f"coupling={coupling}: must be in (0, 1) (IF value at the neighbour actuator)")
    return pitch_m / np.sqrt(-2.0 * np.log(coupling))


#: constructor defaults are the schema's (ristretto_grid.config: the one place defaults live)
_DM_DEFAULTS = DMConfig()
_FIDELITY_DEFAULTS = FidelityConfig()

class GaussianDM:
    """A continuous-facesheet DM with Gaussian influence functions on a square grid.

    Parameters
    ----------
    pupil : Pupil
        The pupil sampling (the IFs are evaluated on ``pupil.grid``).
    n_across : int
        Actuators across the pupil (pitch = D / (n_across - 1)).
    coupling : float
        IF value at the nearest-neighbour actuator.
    stroke_m : float
        Full surface stroke [m]; positions are clipped to +-stroke_m / 2.
    active : sequence of int or None
        Device indices of the actuators to keep; None: automatic selection by
        ``min_illumination``.
    min_illumination : float
        Minimal fraction of an IF's volume on the pupil for the automatic selection.
    cutoff_pitch : float
        IF truncation distance in pitches (along x and along y).
    dead_actuators : iterable of int
        Device indices of dead actuators (held at ``dead_value_m``).
    n_dead_random : int
        Number of further dead actuators drawn at random (seeded by ``dead_seed``).
    dead_seed : int
        Seed of that draw.
    dead_value_m : float
        Surface position [m] at which dead actuators are stuck (within +-stroke_m / 2).
    """

    kind = "dm"

    def __init__(self, pupil: Pupil, n_across: int, coupling: float, stroke_m: float,
                 active: Optional[Sequence[int]] = None,
                 min_illumination: float = _DM_DEFAULTS.hodm_min_illumination,
                 cutoff_pitch: float = 3.0, dead_actuators: Iterable[int] = (),
                 n_dead_random: int = _DM_DEFAULTS.n_dead_random, dead_seed: int = _DM_DEFAULTS.dead_seed,
                 dead_value_m: float = _DM_DEFAULTS.dead_value_m):
        if n_across < 2:
            raise ValueError(f"n_across={n_across}: at least 2 actuators across")
        if stroke_m <= 0:
            raise ValueError(f"stroke_m={stroke_m}: must be > 0")
        self.pupil = pupil
        self.n_across = int(n_across)
        self.coupling = float(coupling)
        self.stroke_m = float(stroke_m)
        self.cutoff_pitch = float(cutoff_pitch)
        self.min_illumination = float(min_illumination)
        self.pitch_m = pupil.diameter_m / (self.n_across - 1)
        self.sigma_m = _gauss_sigma(self.pitch_m, self.coupling)

        n = pupil.n_px
        act_grid = hcipy.make_actuator_positions(self.n_across, self.pitch_m)
        self._xa = np.asarray(act_grid.x).reshape(self.n_across, self.n_across)[0].copy()
        self._ya = np.asarray(act_grid.y).reshape(self.n_across, self.n_across)[:, 0].copy()
        xp = np.asarray(pupil.grid.x).reshape(n, n)[0]
        yp = np.asarray(pupil.grid.y).reshape(n, n)[:, 0]
        self._gx64 = self._g1d(xp, self._xa)            # (n_px, n_across)
        self._gy64 = self._g1d(yp, self._ya)
        w = np.asarray(pupil.transmission, dtype=np.float64)

        if active is None:
            active = self._auto_active(w)
        active = np.unique(np.asarray(active, dtype=np.int64))
        if active.size == 0 or active.min() < 0 or active.max() >= self.n_across ** 2:
            raise ValueError("active actuators: device indices in [0, n_across**2)")
        self.active = active
        self.active.setflags(write=False)
        self.n_act = int(active.size)
        iy, ix = np.divmod(active, self.n_across)
        self.positions_m = np.stack([self._xa[ix], self._ya[iy]], axis=1)

        # Sparse IF matrix (surface per unit command), rows: pixel iy*n+ix, cols: active act.
        gx = scipy.sparse.csc_matrix(self._gx64)
        gy = scipy.sparse.csc_matrix(self._gy64)
        full = scipy.sparse.kron(gy, gx, format="csc")
        self.influence = full[:, active].tocsr().astype(np.float32)
        self.influence.sort_indices()

        # Separable evaluation buffers (OPD = 2 x surface folded into Gy).
        self._gx_t = np.ascontiguousarray(self._gx64.T, dtype=np.float32)      # (na, n)
        self._gy2 = np.ascontiguousarray(2.0 * self._gy64, dtype=np.float32)  # (n, na)
        self._cgrid = np.zeros((self.n_across, self.n_across), dtype=np.float32)
        self._tmp = np.empty((n, self.n_across), dtype=np.float32)
        self._weights = w
        self._G: Optional[np.ndarray] = None
        self._chol: Dict[float, Any] = {}

        dev2act = -np.ones(self.n_across ** 2, dtype=np.int64)
        dev2act[active] = np.arange(self.n_act)
        self._dev2act = dev2act
        self.dead_actuators = tuple(int(d) for d in dead_actuators)
        dead = dev2act[[d for d in self.dead_actuators if 0 <= d < self.n_across ** 2]] \
            if self.dead_actuators else np.zeros(0, dtype=np.int64)
        dead = dead[dead >= 0]
        self.dead_random = self._draw_dead(int(n_dead_random), int(dead_seed), dead)
        if self.dead_random:
            dead = np.concatenate([dead, dev2act[list(self.dead_random)]])
        self.dead = np.unique(np.asarray(dead, dtype=np.int64))   # indices in the command vector
        self.dead_device = self.active[self.dead]                 # their device indices
        if abs(dead_value_m) > 0.5 * self.stroke_m:
            raise ValueError(f"dead_value_m={dead_value_m}: within +-stroke_m / 2 = {0.5 * self.stroke_m:g} m")
        self.dead_value_m = float(dead_value_m)
        self._live = np.ones(self.n_act, dtype=bool)
        self._live[self.dead] = False

        self.position_m = np.zeros(self.n_act)
        self.position_m[self.dead] = self.dead_value_m
        self.n_clipped = 0
        self._clip_buf = np.empty(self.n_act)

    def _draw_dead(self, n: int, seed: int, listed: np.ndarray) -> tuple:
        """Device indices of ``n`` random dead actuators (see the module docstring)."""
        if n < 0:
            raise ValueError(f"n_dead_random={n}: must be >= 0")
        if n == 0:
            return ()
        p = self.pupil
        ix = np.clip(np.rint((self.positions_m[:, 0] + 0.5 * p.diameter_m) / p.pixel_m - 0.5), 0, p.n_px - 1)
        iy = np.clip(np.rint((self.positions_m[:, 1] + 0.5 * p.diameter_m) / p.pixel_m - 0.5), 0, p.n_px - 1)
        on = np.asarray(p.transmission)[(iy * p.n_px + ix).astype(np.int64)] > 0.5
        on[listed] = False
        cand = self.active[on]
        if n > cand.size:
            raise ValueError(f"n_dead_random={n}: only {cand.size} candidate actuators on the pupil")
        return tuple(int(d) for d in np.sort(np.random.default_rng(seed).choice(cand, size=n, replace=False)))

    def dead_record(self) -> Dict[str, Any]:
        """The dead actuators in effect, for the run record: device indices and stuck surface [m]."""
        return {"dead_actuators": [int(d) for d in self.dead_device], "dead_value_m": self.dead_value_m}

    # ------------------------------------------------------------------ geometry
    def _g1d(self, xp: np.ndarray, xa: np.ndarray) -> np.ndarray:
        u = xp[:, None] - xa[None, :]
        g = np.exp(-0.5 * (u / self.sigma_m) ** 2)
        g[np.abs(u) > self.cutoff_pitch * self.pitch_m + 1e-12] = 0.0
        return g

    def _auto_active(self, w: np.ndarray) -> np.ndarray:
        n = self.pupil.n_px
        dx = self.pupil.pixel_m
        # IF volume on the pupil, for every device actuator: Gy^T W Gx (w as an n x n map)
        on_pupil = self._gy64.T @ w.reshape(n, n) @ self._gx64          # (na_y, na_x)
        total = 2.0 * np.pi * self.sigma_m ** 2 / dx ** 2                # untruncated volume [px]
        frac = (on_pupil / total).ravel()
        return np.nonzero(frac >= self.min_illumination)[0]

    @property
    def device_index(self) -> np.ndarray:
        """Device indices of the command-vector entries (same as ``active``)."""
        return self.active

    def identity(self) -> Dict[str, Any]:
        """What defines the IFs (for cache keys of artefacts built on them)."""
        d = {"dm_kind": self.kind, "dm_version": DM_MODEL_VERSION, "n_across": self.n_across,
             "coupling": self.coupling, "cutoff_pitch": self.cutoff_pitch,
             "n_px": self.pupil.n_px, "n_act": self.n_act,
             "active": hashlib.sha256(self.active.astype("<i8").tobytes()).hexdigest()[:16]}
        if self.dead.size:   # only then: the keys of DMs without dead actuators are unchanged
            d["dead"] = [int(i) for i in self.dead_device]
        return d

    # ------------------------------------------------------------------ optics
    def opd_m(self, commands_m: np.ndarray, out: Optional[np.ndarray] = None) -> np.ndarray:
        """OPD [m] (flat, n_px**2, float32) = 2 x surface of the mirror at ``commands_m``.

        Pure linear map (no clipping, no dynamics). ``commands_m`` may be (n_act,) or
        (k, n_act) (then the result is (k, n_px**2)).
        """
        c = np.asarray(commands_m)
        n = self.pupil.n_px
        if c.ndim == 2:
            grid = np.zeros((c.shape[0], self.n_across ** 2), dtype=np.float32)
            grid[:, self.active] = c
            grid = grid.reshape(-1, self.n_across, self.n_across)
            res = np.matmul(np.matmul(self._gy2, grid), self._gx_t)
            res = res.reshape(c.shape[0], n * n)
            if out is not None:
                out[...] = res
                return out
            return res
        if c.shape != (self.n_act,):
            raise ValueError(f"commands of shape {c.shape}, expected ({self.n_act},)")
        self._cgrid.ravel()[self.active] = c
        if out is None:
            out = np.empty(n * n, dtype=np.float32)
        np.matmul(self._gy2, self._cgrid, out=self._tmp)
        if out.dtype == np.float32 and out.flags.c_contiguous:
            np.matmul(self._tmp, self._gx_t, out=out.reshape(n, n))
        else:
            out.reshape(n, n)[...] = self._tmp @ self._gx_t
        return out

    def current_opd_m(self, out: Optional[np.ndarray] = None) -> np.ndarray:
        """OPD [m] of the mirror at its current position (flat, n_px**2, float32)."""
        return self.opd_m(self.position_m, out=out)

    # ------------------------------------------------------------------ fitting
    @property
    def geometric_covariance(self) -> np.ndarray:
        """G = IF^T W IF (n_act x n_act, float64; W = pupil transmission), surface IFs."""
        if self._G is None:
            F = self.influence.astype(np.float64)
            G = (F.T @ F.multiply(self._weights[:, None]).tocsc()).toarray()
            self._G = 0.5 * (G + G.T)
        return self._G

    def _cho(self, regularisation: float):
        """Cholesky factor of ``G + lam`` on the live actuators (all of them when none is dead)."""
        if regularisation not in self._chol:
            G = self.geometric_covariance
            if self.dead.size:
                G = G[np.ix_(self._live, self._live)]
            lam = regularisation * float(np.mean(np.diag(G)))
            self._chol[regularisation] = scipy.linalg.cho_factor(G + lam * np.eye(G.shape[0]), lower=True)
        return self._chol[regularisation]

    def _solve(self, regularisation: float, rhs: np.ndarray) -> np.ndarray:
        """``(G + lam)^-1 rhs`` over the live actuators; dead rows of the result are 0."""
        if not self.dead.size:
            return scipy.linalg.cho_solve(self._cho(regularisation), rhs)
        out = np.zeros(rhs.shape)
        out[self._live] = scipy.linalg.cho_solve(self._cho(regularisation), rhs[self._live])
        return out

    def fit_commands(self, opd_m: np.ndarray, regularisation: float = 1e-3) -> np.ndarray:
        """Regularised least-squares surface commands [m] whose OPD best fits ``opd_m`` [m].

        ``opd_m``: (n_px**2,) or (k, n_px**2). Weighted by the pupil transmission; Tikhonov
        term ``regularisation x mean(diag G)`` (relative to an actuator's pupil weight).
        """
        opd = np.asarray(opd_m, dtype=np.float64)
        n = self.pupil.n_px
        wmap = (opd * self._weights).reshape(-1, n, n)
        # IF^T W opd, separably: Gy^T (W opd) Gx -> (k, na, na) restricted to active
        rhs = np.matmul(np.matmul(self._gy64.T, wmap), self._gx64).reshape(wmap.shape[0], -1)
        rhs = rhs[:, self.active].T                                  # (n_act, k)
        c = self._solve(regularisation, rhs) / 2.0
        return c[:, 0] if opd.ndim == 1 else c.T

    def projection_from(self, other: "GaussianDM", regularisation: float = 1e-3) -> np.ndarray:
        """Matrix P (n_act x other.n_act) with ``P @ c_other`` = LS fit of ``other``'s surface.

        Both DMs must live on the same pupil; used for the HODM -> LODM offload.
        """
        if other.pupil.n_px != self.pupil.n_px:
            raise ValueError("both DMs must be sampled on the same pupil grid")
        Fo = other.influence.astype(np.float64)
        Fs = self.influence.astype(np.float64)
        rhs = (Fs.T @ Fo.multiply(self._weights[:, None]).tocsc()).toarray()   # (n_act, n_other)
        # surface-to-surface: (G + lam) c = F_s^T W F_o c_o (the factors of 2 cancel)
        return self._solve(regularisation, rhs)

    # ------------------------------------------------------------------ actuators
    def _clip(self, commands_m: np.ndarray) -> np.ndarray:
        """Clipped copy of the command (internal buffer); sets ``n_clipped`` (live actuators)."""
        c = np.asarray(commands_m, dtype=np.float64)
        if c.shape != (self.n_act,):
            raise ValueError(f"commands of shape {c.shape}, expected ({self.n_act},)")
        half = 0.5 * self.stroke_m
        out = self._clip_buf
        np.clip(c, -half, half, out=out)
        over = np.abs(c) > half
        if self.dead.size:
            over[self.dead] = False
            out[self.dead] = self.dead_value_m
        self.n_clipped = int(np.count_nonzero(over))
        return out

    def reset(self) -> None:
        """Back to the bias (flat) position (dead actuators at their stuck value)."""
        self.position_m[:] = 0.0
        self.position_m[self.dead] = self.dead_value_m
        self.n_clipped = 0

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(n_across={self.n_across}, n_act={self.n_act}, "
                f"pitch={self.pitch_m:.4g} m, coupling={self.coupling}, stroke={self.stroke_m:.3g} m)")


class HODM(GaussianDM):
    """The high-order MEMS DM (BMC 2k class, 41 x 41 at paper fidelity).

    Parameters (besides :class:`GaussianDM`'s)
    ------------------------------------------
    dynamics : bool
        Enable the 2nd-order actuator response (else infinite bandwidth).
    resonance_hz, damping : float
        Resonance frequency [Hz] and damping ratio of the 2nd-order response.
    frame_dt_s : float or None
        Default step length [s] for :meth:`step`.
    """

    kind = "hodm"

    def __init__(self, pupil: Pupil, n_across: int = _FIDELITY_DEFAULTS.hodm_actuators,
                 coupling: float = _DM_DEFAULTS.hodm_coupling, stroke_m: float = _DM_DEFAULTS.hodm_stroke_m,
                 dynamics: bool = _DM_DEFAULTS.hodm_dynamics, resonance_hz: float = _DM_DEFAULTS.hodm_resonance_hz,
                 damping: float = _DM_DEFAULTS.hodm_damping, frame_dt_s: Optional[float] = None, **kw):
        super().__init__(pupil, n_across, coupling, stroke_m, **kw)
        if resonance_hz <= 0 or damping <= 0:
            raise ValueError("resonance_hz and damping must be > 0")
        self.dynamics = bool(dynamics)
        self.resonance_hz = float(resonance_hz)
        self.damping = float(damping)
        self.frame_dt_s = frame_dt_s
        self.velocity_mps = np.zeros(self.n_act)
        self._disc: Dict[float, np.ndarray] = {}
        self._buf = np.empty(self.n_act)

    @classmethod
    def from_config(cls, dm: DMConfig, fidelity: FidelityConfig, pupil: Pupil, rate_hz: float) -> "HODM":
        """HODM of the ``dm`` block (``hodm_*``, dead actuators), ``fidelity.hodm_actuators``
        across, its dynamics discretised at the loop frame 1 / ``rate_hz`` (``xao.rate_hz``)."""
        d = dm
        return cls(pupil, n_across=int(fidelity.hodm_actuators), coupling=float(d.hodm_coupling),
                   stroke_m=float(d.hodm_stroke_m), dynamics=bool(d.hodm_dynamics),
                   resonance_hz=float(d.hodm_resonance_hz), damping=float(d.hodm_damping),
                   frame_dt_s=1.0 / float(rate_hz),
                   dead_actuators=list(d.dead_actuators), n_dead_random=int(d.n_dead_random),
                   dead_seed=int(d.dead_seed), dead_value_m=float(d.dead_value_m),
                   min_illumination=float(d.hodm_min_illumination))

    def discretisation(self, dt_s: float) -> np.ndarray:
        """Exact ZOH discretisation [[a00, a01, b0], [a10, a11, b1]] of the 2nd-order response.

        State (x [m], v [m/s]); x_{k+1} = a00 x + a01 v + b0 u, v_{k+1} = a10 x + a11 v + b1 u.
        """
        key = float(dt_s)
        if key not in self._disc:
            w = 2.0 * np.pi * self.resonance_hz
            z = self.damping
            M = np.zeros((3, 3))
            M[0, 1] = 1.0
            M[1, 0] = -w * w
            M[1, 1] = -2.0 * z * w
            M[1, 2] = w * w
            E = scipy.linalg.expm(M * key)
            self._disc[key] = E[:2, :3].copy()
        return self._disc[key]

    def step(self, commands_m: np.ndarray, dt_s: Optional[float] = None) -> int:
        """Apply a command for one step of ``dt_s`` [s]; returns the number of clipped actuators.

        Clipping to +-stroke/2 and dead actuators (held at ``dead_value_m``) come first; with dynamics the
        position then follows the 2nd-order response over ``dt_s`` (default ``frame_dt_s``),
        otherwise it equals the clipped command. ``position_m`` holds the result.
        """
        u = self._clip(commands_m)
        if not self.dynamics:
            self.position_m[:] = u
            return self.n_clipped
        dt = self.frame_dt_s if dt_s is None else dt_s
        if dt is None or dt <= 0:
            raise ValueError("HODM with dynamics needs dt_s > 0 (or frame_dt_s)")
        (a00, a01, b0), (a10, a11, b1) = self.discretisation(dt)
        x, v, t = self.position_m, self.velocity_mps, self._buf
        # t = x_new; v = a10 x + a11 v + b1 u; x = t
        np.multiply(x, a00, out=t)
        t += a01 * v
        t += b0 * u
        v *= a11
        v += a10 * x
        v += b1 * u
        x[:] = t
        if self.dead.size:
            x[self.dead] = self.dead_value_m
            v[self.dead] = 0.0
        return self.n_clipped

    def reset(self) -> None:
        super().reset()
        self.velocity_mps[:] = 0.0


def alpao_active(n_across: int) -> np.ndarray:
    """Device indices of the ALPAO-type circular actuator layout (11 across -> 97)."""
    r_lim = (n_across - 1) / 2.0 + 0.4
    j = np.arange(n_across) - (n_across - 1) / 2.0
    X, Y = np.meshgrid(j, j)
    return np.nonzero((X ** 2 + Y ** 2).ravel() <= r_lim ** 2)[0]


class LODM(GaussianDM):
    """The low-order woofer (ALPAO 97: 11 across, the 97 actuators inside a circle).

    Linear rise time: after a new command the position moves linearly from where it is to
    the new target, reaching it ``rise_time_s`` later.
    """

    kind = "lodm"

    def __init__(self, pupil: Pupil, n_across: int = _FIDELITY_DEFAULTS.lodm_actuators,
                 coupling: float = _DM_DEFAULTS.lodm_coupling, stroke_m: float = _DM_DEFAULTS.lodm_stroke_m,
                 rise_time_s: float = _DM_DEFAULTS.lodm_rise_time_s, **kw):
        kw.setdefault("active", alpao_active(n_across))
        super().__init__(pupil, n_across, coupling, stroke_m, **kw)
        if rise_time_s < 0:
            raise ValueError(f"rise_time_s={rise_time_s}: must be >= 0")
        self.rise_time_s = float(rise_time_s)
        self.target_m = np.zeros(self.n_act)
        self._start_m = np.zeros(self.n_act)
        self._t_since_s = np.inf

    @classmethod
    def from_config(cls, dm: DMConfig, fidelity: FidelityConfig, pupil: Pupil) -> "LODM":
        """LODM of the ``dm`` block (``lodm_*``), ``fidelity.lodm_actuators`` across."""
        d = dm
        return cls(pupil, n_across=int(fidelity.lodm_actuators), coupling=float(d.lodm_coupling),
                   stroke_m=float(d.lodm_stroke_m), rise_time_s=float(d.lodm_rise_time_s))

    def step(self, commands_m: Optional[np.ndarray], dt_s: float) -> int:
        """Set the command (None: keep the current one) and advance by ``dt_s`` [s].

        A command different from the current target restarts a linear ramp from the current
        position. Returns the number of clipped actuators of the last command.
        """
        if commands_m is not None:
            u = self._clip(commands_m)
            if not np.array_equal(u, self.target_m):
                self._start_m[:] = self.position_m
                self.target_m[:] = u
                self._t_since_s = 0.0
        self._t_since_s += dt_s
        if self.rise_time_s == 0 or self._t_since_s >= self.rise_time_s:
            self.position_m[:] = self.target_m
        else:
            f = self._t_since_s / self.rise_time_s
            np.subtract(self.target_m, self._start_m, out=self.position_m)
            self.position_m *= f
            self.position_m += self._start_m
        return self.n_clipped

    @property
    def at_rest(self) -> bool:
        """True when the position has reached the target (no ramp in progress)."""
        return self.rise_time_s == 0 or self._t_since_s >= self.rise_time_s

    def position_after_m(self, dt_s: float, out: Optional[np.ndarray] = None) -> np.ndarray:
        """The position ``dt_s`` [s] from now if no new command comes (the linear rise
        continues towards the current target); does not change the state."""
        out = np.empty(self.n_act) if out is None else out
        if self.rise_time_s == 0 or self._t_since_s + dt_s >= self.rise_time_s:
            out[:] = self.target_m
            return out
        f = (self._t_since_s + dt_s) / self.rise_time_s
        np.subtract(self.target_m, self._start_m, out=out)
        out *= f
        out += self._start_m
        return out

    def reset(self) -> None:
        super().reset()
        self.target_m[:] = 0.0
        self._start_m[:] = 0.0
        self._t_since_s = np.inf


def bench_dm(n_px: int = 120, n_act: int = 41, repeat: int = 2000, rounds: int = 5) -> Dict[str, float]:
    """Time one HODM application [ms] at ``n_px`` / ``n_act`` (min over ``rounds``).

    Returns ``{"separable_ms": ..., "sparse_ms": ..., "n_act": ...}``: the separable
    ``opd_m`` (used) and the CSR product ``2 * influence @ c`` (for comparison).
    """
    dm = HODM(make_pupil(n_px), n_across=n_act)
    rng = np.random.default_rng(0)
    c = (rng.standard_normal(dm.n_act) * 1e-7).astype(np.float32)
    out = np.empty(n_px * n_px, dtype=np.float32)
    F2 = (2.0 * dm.influence).astype(np.float32).tocsr()

    def _t(f):
        best = np.inf
        for _ in range(rounds):
            t0 = time.perf_counter()
            for _ in range(repeat):
                f()
            best = min(best, (time.perf_counter() - t0) / repeat)
        return best * 1e3

    return {"separable_ms": _t(lambda: dm.opd_m(c, out=out)), "sparse_ms": _t(lambda: F2 @ c),
            "n_act": float(dm.n_act)}
