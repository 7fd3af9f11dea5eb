"""Control laws of the Fourier model: optimized modal gains and an ideal-predictor bound.

Selected by the same keys as the end-to-end loop: ``xao.gain_mode = fixed | optimized`` and
``xao.controller = integrator | predictive`` (:mod:`ristretto_grid.control.laws`).

Optimized gains (``gain_mode=optimized``, ``controller=integrator``)
--------------------------------------------------------------------
Per spatial frequency ``k`` of each WFS's domain, the integrator gain minimising

    sigma^2(k, g) = W(k) sum_l w_l |E_g(k . v_l)|^2 + N(k) <|H_g|^2>,

the servo-lag plus noise PSD of :mod:`ristretto_grid.fourier.terms` (frozen flow: the temporal
PSD of the Fourier mode ``k`` is a sum of lines at ``f = k . v_l`` with powers ``w_l W(k)``, so
the temporal integral is closed-form); ``N(k)`` is the per-frame noise PSD before the noise gain
(``terms.noise_psd`` at unit noise gain). The minimum is taken over a geometric grid of
``N_GRID`` gains up to the e2e bound ``g_max(d) / xao.gain_margin``
(:func:`ristretto_grid.servo.gain_grid`), exactly the bound of the end-to-end optimiser.
Aliasing and differential refraction are then computed with the gain chosen at each ``k`` (they
are not part of the optimisation, as in the e2e optimiser, which sees aliasing as signal). This is the Fourier-domain counterpart of Gendron & Lena (1994) per Fourier mode.

Weighted fusion (``xao.fusion=weighted``)
-----------------------------------------
:func:`fuse_groups`: on the B-WFS domain the per-frequency inverse-variance weights of the two
sensors' noise, the fused noise and the weight-blended gain (then the law of ``controller``).

IIR laws (``controller=iir``)
-----------------------------
Each mode bin of ``xao.iir_bins`` is the ring of spatial frequencies its KL modes sit at (as
:func:`mode_gains`), controlled by the bin's :class:`ristretto_grid.servo.IIRLaw` (its
stability is checked by ``config.validate``).

Ideal-predictor bound (``controller=predictive``)
-------------------------------------------------
A perfect ``d``-frame predictor removes the loop delay: the command acting in frame k is what a
*delay-free* integrator would command from the measurements up to frame k,
``a_k = (1 - leak) a_{k-1} + g (phi_k + n_k - a_k)``: :class:`ristretto_grid.servo.DelayCompensated`
(stable for every g > 0). Its gain is optimised per ``k`` as above (grid ``1e-3 .. 1e3``; the
fixed ``xao.gain`` is irrelevant for an ideal predictor, so ``gain_mode`` is ignored). Without
noise the servo-lag vanishes (``g -> inf``); with noise the bound keeps the lag/noise trade-off
of a first-order filter. It is the bound of *delay compensation*; it is not a bound on every
predictor: a Wiener predictor of a few frozen-flow lines could also average noise better than a
first-order filter.

Public API
----------
``is_adaptive(xao)``                    -> bool (anything but fixed integrator)
``expand_groups(model, groups, w_open)`` -> the model's (domain, wfs, controller) groups split by gain
``mode_gains(model)``                   -> per-KL-mode gains of each WFS (for the record's ``mode`` dim)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Dict, List, Tuple

import numpy as np

from ..config import XaoConfig
from ..servo import DelayCompensated, IIRLaw, Integrator, gain_grid
from .psd import piston_filter
from .terms import noise_psd

N_GRID = 48
PREDICTIVE_GRID = np.geomspace(1e-3, 1e3, 61)


def _keys(xao: XaoConfig) -> Tuple[str, str]:
    return str(xao.gain_mode), str(xao.controller)


def is_adaptive(xao: XaoConfig) -> bool:
    """True unless the loop is the fixed-gain integrator."""
    return _keys(xao) != ("fixed", "integrator")


@dataclass(frozen=True)
class _UnitNoise:
    noise_gain: float = 1.0


def _laws(model: Any, ctrl: Any, predictive: bool) -> List[Any]:
    if predictive:
        return [DelayCompensated(ctrl.rate_hz, float(g), ctrl.leak) for g in PREDICTIVE_GRID]
    grid = gain_grid(int(ctrl.delay_frames), float(ctrl.leak), float(model.c.xao.gain_margin), N_GRID)
    return [Integrator(ctrl.rate_hz, int(ctrl.delay_frames), float(g), float(ctrl.leak)) for g in grid]


def optimal_law_index(model: Any, domain: np.ndarray, wfs: Any, laws: List[Any], w_open: np.ndarray) -> np.ndarray:
    """Index into ``laws`` of the law minimising servo + noise at each point of ``domain``
    (array over ``domain``'s True points, in their order)."""
    g = model.grid
    lay = model.layers
    kx, ky = g.kx[domain], g.ky[domain]
    w = w_open[domain]
    noise = np.zeros(kx.shape)
    if bool(model.c.noise.enabled):
        pf = piston_filter(g.k, model.diameter_m)
        noise = noise_psd(g, domain, wfs, _UnitNoise(), piston=pf)[domain]
    f_l = [kx * ux + ky * uy for ux, uy in zip(lay.vx_mps, lay.vy_mps)]
    best = np.full(kx.shape, np.inf)
    idx = np.zeros(kx.shape, dtype=int)
    servo_of = _integrator_servo(laws, lay.weights, f_l) if model.turbulence else None
    for i, law in enumerate(laws):
        if servo_of is not None:
            servo = servo_of(law.gain)
        else:
            servo = np.zeros(kx.shape)
            if model.turbulence:
                for wl, f in zip(lay.weights, f_l):
                    servo += wl * np.abs(law.rejection(f)) ** 2
        cost = servo * w + noise * law.noise_gain
        better = cost < best
        best[better] = cost[better]
        idx[better] = i
    return idx


def _integrator_servo(laws: List[Any], weights: Any, f_l: List[np.ndarray]) -> Any:
    """For candidate integrators that differ only in gain: ``g -> sum_l w_l |E_g(f_l)|^2`` in real
    arithmetic (``|E|^2 = |N|^2 / (|N|^2 + 2 g Re(N conj z^-d) + g^2)``), with the gain-free
    factors computed once per layer; None for any other set of laws."""
    if not laws or not all(type(law) is Integrator for law in laws):
        return None
    rate, d, leak = laws[0].rate_hz, int(laws[0].delay_frames), float(laws[0].leak)
    if any((law.rate_hz, int(law.delay_frames), float(law.leak)) != (rate, d, leak) for law in laws):
        return None
    c = 1.0 - leak
    parts = []
    for wl, f in zip(weights, f_l):
        om = (2 * np.pi / rate) * np.asarray(f, dtype=float)
        n2 = 1.0 + c * c - 2.0 * c * np.cos(om)
        parts.append((float(wl), n2, np.cos(d * om) - c * np.cos((d - 1) * om)))

    def servo(g: float) -> np.ndarray:
        out = np.zeros(parts[0][1].shape)
        for wl, n2, cross in parts:
            out += wl * (n2 / (n2 + (2.0 * g) * cross + g * g))
        return out
    return servo


def expand_groups(model: Any, groups: List[Tuple[np.ndarray, Any, Any]], w_open: np.ndarray
                  ) -> List[Tuple[np.ndarray, Any, Any]]:
    """Split each ``(domain, wfs, controller)`` group of :meth:`FourierModel.psd_terms` into
    sub-domains of one optimised law each (unchanged for the fixed integrator). Also stores
    ``model.control_map``: one ``(domain, gains over the domain)`` per group, for
    :func:`mode_gains` and the info."""
    mode, ctl = _keys(model.c.xao)
    if (mode, ctl) == ("fixed", "integrator"):
        return groups
    if ctl == "iir":
        return _iir_groups(model, groups)
    out = []
    maps = []
    for dom, wfs, ctrl in groups:
        laws = _laws(model, ctrl, ctl == "predictive")
        idx = optimal_law_index(model, dom, wfs, laws, w_open)
        gains = np.array([law.gain for law in laws])[idx]
        maps.append((dom, gains))
        for i in np.unique(idx):
            sub = np.zeros_like(dom)
            sub[dom] = idx == i
            out.append((sub, wfs, laws[int(i)]))
    model.control_map = maps
    return out


def _iir_groups(model: Any, groups: List[Tuple[np.ndarray, Any, Any]]) -> List[Tuple[np.ndarray, Any, Any]]:
    """``xao.controller=iir``: each group's domain split into the rings of its mode bins (mode
    j, 1-based, at ``sqrt((j-1)/pi)/D <= |k| < sqrt(j/pi)/D``, as :func:`mode_gains`), each
    ring with its bin's :class:`~ristretto_grid.servo.IIRLaw` at ``iir_gain x`` the group's gain."""
    x = model.c.xao
    bins = [int(b) for b in x.iir_bins]
    k = model.grid.k
    edges = [np.sqrt((b - 1) / np.pi) / model.diameter_m for b in bins] + [np.inf]
    out, maps = [], []
    for dom, wfs, ctrl in groups:
        gains = np.zeros(int(np.count_nonzero(dom)))
        for i in range(len(bins)):
            sub = dom & (k >= edges[i]) & (k < edges[i + 1])
            if not np.any(sub):
                continue
            law = IIRLaw(ctrl.rate_hz, int(ctrl.delay_frames), float(x.iir_gain[i]) * float(ctrl.gain),
                         tuple(float(v) for v in x.iir_poles[i]), tuple(float(v) for v in x.iir_zeros[i]))
            gains[sub[dom]] = law.gain
            out.append((sub, wfs, law))
        maps.append((dom, gains))
    model.control_map = maps
    return out


#: gains of the fused B-WFS domain, quantised to this many values between the two sensors' gains
N_FUSED_GAINS = 17


def fuse_groups(model: Any, groups: List[Tuple[np.ndarray, Any, Any]], noise_on: Dict[int, bool]
                ) -> Tuple[List[Tuple[np.ndarray, Any, Any]], np.ndarray]:
    """``xao.fusion=weighted`` (control/fusion.py) on the B-WFS domain: per spatial frequency
    the inverse-variance weight ``w_R = N_B / (N_R + N_B)`` of the two sensors' per-frame noise
    PSDs ``N_S`` (0 for a sensor without noise); the fused noise is ``w_R N_R``, the loop gain
    ``w_R g_R + (1 - w_R) g_B`` (quantised to :data:`N_FUSED_GAINS` values). Aliasing,
    refraction and chromatism stay those of the sensor of the larger weight (an approximation:
    the e2e loop mixes the two sensors' aliased signals with the same weights).

    Returns the new groups (the B-WFS group split by dominant sensor and gain) and the factor
    on the noise PSD of each point (``w_R`` or ``1 - w_R`` in the fused domain, 1 elsewhere)."""
    factor = np.ones(model.grid.k.shape)
    if str(model.c.xao.fusion) != "weighted" or len(groups) < 2:
        return groups, factor
    (rd, wfs_r, ctrl_r), (bd, wfs_b, ctrl_b) = groups[0], groups[1]
    g = model.grid
    pf = piston_filter(g.k, model.diameter_m)

    def unit_noise(wfs: Any) -> np.ndarray:
        if not noise_on[id(wfs)]:
            return np.zeros(int(np.count_nonzero(bd)))
        return noise_psd(g, bd, wfs, _UnitNoise(), piston=pf)[bd]

    n_r, n_b = unit_noise(wfs_r), unit_noise(wfs_b)
    tot = n_r + n_b
    w = np.where(tot > 0, n_b / np.where(tot > 0, tot, 1.0), 0.5)
    levels = np.linspace(0.0, 1.0, N_FUSED_GAINS)
    wq = levels[np.abs(w[:, None] - levels[None, :]).argmin(axis=1)]
    r_dom = w >= 0.5
    factor[bd] = np.where(r_dom, w, 1.0 - w)
    out = [groups[0]]
    for lvl in np.unique(wq):
        gain = lvl * float(ctrl_r.gain) + (1.0 - lvl) * float(ctrl_b.gain)
        law = Integrator(ctrl_b.rate_hz, int(ctrl_b.delay_frames), gain, float(ctrl_b.leak))
        for dominant, wfs in ((True, wfs_r), (False, wfs_b)):
            sel = (wq == lvl) & (r_dom == dominant)
            if np.any(sel):
                sub = np.zeros_like(bd)
                sub[bd] = sel
                out.append((sub, wfs, law))
    return out + list(groups[2:]), factor


def control_info(model: Any) -> Dict[str, Any]:
    """Scalars for the result's info: the keys and the median optimised gain per WFS."""
    mode, ctl = _keys(model.c.xao)
    info: Dict[str, Any] = {"gain_mode": mode, "controller": ctl}
    maps = getattr(model, "control_map", None)
    if maps:
        for name, (dom, gains) in zip(("rwfs", "bwfs"), maps):
            info[f"median_gain_{name}"] = float(np.median(gains)) if gains.size else float("nan")
    return info


def mode_gains(model: Any) -> Dict[str, np.ndarray]:
    """Per-KL-mode gains (``fidelity.n_modes``,) of each WFS group: mode j (1-based) sits at
    ``|k| = sqrt(j / pi) / D`` (KL modes ordered by spatial frequency); its gain is the median
    over the domain's points in the ring ``sqrt((j-1)/pi)/D <= |k| < sqrt(j/pi)/D``, widened to the
    nearest points when the ring is empty; NaN outside that WFS's domain. Needs
    :meth:`FourierModel.psd_terms` to have run (empty dict for the fixed integrator)."""
    maps = getattr(model, "control_map", None)
    if not maps:
        return {}
    n = int(model.c.fidelity.n_modes)
    j = np.arange(1, n + 1)
    r_lo = np.sqrt((j - 1) / np.pi) / model.diameter_m
    r_hi = np.sqrt(j / np.pi) / model.diameter_m
    out = {}
    for name, (dom, gains) in zip(("rwfs", "bwfs"), maps):
        k = model.grid.k[dom]
        g = np.full(n, np.nan)
        if k.size:
            order = np.argsort(k)
            ks, gs = k[order], gains[order]
            lo = np.searchsorted(ks, r_lo)
            hi = np.searchsorted(ks, r_hi)
            inside = (r_hi > ks[0]) & (r_lo <= ks[-1])
            for m in np.flatnonzero(inside):
                a, b = lo[m], max(hi[m], lo[m] + 1)
                g[m] = np.median(gs[min(a, ks.size - 1):min(b, ks.size)])
        out[name] = g
    return out
