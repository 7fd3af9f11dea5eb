"""Which control law a run uses: ``xao.controller`` x ``xao.gain_mode``.

``make_law(xao, n_modes, b_modes)`` builds the controller of the ``xao`` block
(:class:`~ristretto_grid.config.XaoConfig`); it is the one factory of the loop's controllers:

=================  ===========  ==========================================================
controller         gain_mode    class
=================  ===========  ==========================================================
integrator         fixed        :class:`~.controllers.ModalIntegrator`
integrator         optimized    :class:`~.modal_gains.OptimizedGainController`
predictive         fixed        :class:`~.predictor.PredictiveController` (fixed fall-back gains)
predictive         optimized    :class:`~.predictor.PredictiveController` (optimised fall-back gains)
iir                fixed        :class:`~.controllers.ModalIIR` (per mode bin, ``xao.iir_*``)
=================  ===========  ==========================================================

Initial gains: ``xao.gain`` on every mode, ``xao.bwfs.gain`` on the B-WFS modes ``b_modes``
(a slice or a 0-based ``(first, end)`` pair, end exclusive; None or an empty range: no B-WFS);
leak ``xao.leak``; delay ``xao.delay_frames``; rate ``xao.rate_hz``.
"""
from __future__ import annotations

from typing import Any, Tuple

import numpy as np

from ..config import XaoConfig
from .controllers import Controller, ModalIIR, ModalIntegrator
from .modal_gains import OptimizedGainController
from .predictor import PredictiveController


def _b_range(b_modes: Any) -> Tuple[int, int]:
    if b_modes is None:
        return 0, 0
    if isinstance(b_modes, slice):
        return int(b_modes.start), int(b_modes.stop)
    return int(b_modes[0]), int(b_modes[1])


def make_law(xao: XaoConfig, n_modes: int, b_modes: Any) -> Controller:
    """The controller of the ``xao`` block (table in the module docstring)."""
    b_lo, b_hi = _b_range(b_modes)
    common = dict(n_modes=int(n_modes), delay_frames=int(xao.delay_frames),
                  gains=np.full(int(n_modes), float(xao.gain)),
                  gains_b=np.full(b_hi - b_lo, float(xao.bwfs.gain)),
                  b_range=(b_lo, b_hi), leak=float(xao.leak))
    ctl, mode = str(xao.controller), str(xao.gain_mode)
    rate = float(xao.rate_hz)
    if mode not in ("fixed", "optimized"):
        raise ValueError(f"xao.gain_mode={mode!r}: one of fixed, optimized")
    if ctl == "integrator":
        if mode == "fixed":
            return ModalIntegrator(common["n_modes"], common["delay_frames"], common["gains"], common["gains_b"],
                                   common["b_range"], leak=common["leak"])
        return OptimizedGainController(**common, rate_hz=rate, update_s=float(xao.gain_update_s),
                                       window_s=float(xao.gain_window_s), settle_s=float(xao.control_settle_s),
                                       gain_margin=float(xao.gain_margin))
    if ctl == "predictive":
        return PredictiveController(**common, rate_hz=rate, order=int(xao.predictor_order),
                                    window_s=float(xao.predictor_window_s),
                                    update_s=float(xao.predictor_update_s),
                                    settle_s=float(xao.control_settle_s),
                                    regularisation=float(xao.predictor_regularisation),
                                    guard_ratio=float(xao.predictor_guard_ratio),
                                    guard_tau_s=float(xao.predictor_guard_tau_s),
                                    optimize_fallback_gains=(mode == "optimized"),
                                    gain_update_s=float(xao.gain_update_s),
                                    gain_window_s=float(xao.gain_window_s),
                                    gain_margin=float(xao.gain_margin))
    if ctl == "iir":
        if mode != "fixed":
            raise ValueError("xao.controller=iir runs its gains as given (xao.gain_mode=fixed)")
        return _iir(xao, common)
    raise ValueError(f"xao.controller={ctl!r}: one of integrator, predictive, iir")


def _iir(xao: XaoConfig, common: dict) -> Controller:
    """The per-bin IIR law: the base gains times each bin's ``iir_gain``."""
    n = common["n_modes"]
    bins = np.asarray([int(b) - 1 for b in xao.iir_bins])
    which = np.searchsorted(bins, np.arange(n), side="right") - 1
    mult = np.asarray([float(v) for v in xao.iir_gain])[which]
    b_lo, b_hi = common["b_range"]
    return ModalIIR.from_bins(n, common["delay_frames"], common["gains"] * mult,
                              common["gains_b"] * mult[b_lo:b_hi], common["b_range"], bins,
                              [list(p) for p in xao.iir_poles], [list(z) for z in xao.iir_zeros])
