"""Which control law a run uses (issue 12): ``xao.controller`` x ``xao.gain_mode``.

``make_law(cfg, n_modes, b_range)`` builds the controller of ``cfg.xao`` (a RunConfig,
DictConfig or plain dict):

=================  ===========  ==========================================================
controller         gain_mode    class
=================  ===========  ==========================================================
integrator         fixed        :class:`~.controllers.ModalIntegrator` (today's law)
integrator         optimized    :class:`~.modal_gains.OptimizedGainController`
predictive         fixed        :class:`~.predictor.PredictiveController` (fixed fall-back gains)
predictive         optimized    :class:`~.predictor.PredictiveController` (optimised fall-back gains)
=================  ===========  ==========================================================

Initial gains: ``xao.gain`` on every mode, ``xao.bwfs.gain`` on the B-WFS modes ``b_range``
(0-based, end exclusive); leak ``xao.leak``; delay ``xao.delay_frames``; rate ``xao.rate_hz``.
"""
from __future__ import annotations

from typing import Any, Mapping, Tuple

import numpy as np

from .controllers import Controller, ModalIntegrator


def _xao(cfg: Any) -> Mapping[str, Any]:
    from ..config import to_plain

    if isinstance(cfg, Mapping) and "rate_hz" in cfg:
        return cfg
    c = to_plain(cfg)
    return c["xao"]


def make_law(cfg: Any, n_modes: int, b_range: Tuple[int, int]) -> Controller:
    """The controller of ``cfg`` (table in the module docstring)."""
    x = dict(_xao(cfg))
    get = x.__getitem__               # every key of the schema is there: no fallback defaults here
    bw = x["bwfs"]
    common = dict(n_modes=int(n_modes), delay_frames=int(get("delay_frames")),
                  gains=np.full(int(n_modes), float(get("gain"))),
                  gains_b=np.full(int(b_range[1]) - int(b_range[0]), float(bw["gain"])),
                  b_range=(int(b_range[0]), int(b_range[1])), leak=float(get("leak")))
    ctl, mode = str(get("controller")), str(get("gain_mode"))
    rate = float(get("rate_hz"))
    if mode not in ("fixed", "optimized"):
        raise ValueError(f"xao.gain_mode={mode!r}: one of fixed, optimized")
    if ctl == "integrator":
        if mode == "fixed":
            return ModalIntegrator(common["n_modes"], common["delay_frames"], common["gains"], common["gains_b"],
                                   common["b_range"], leak=common["leak"])
        from .modal_gains import OptimizedGainController

        return OptimizedGainController(**common, rate_hz=rate, update_s=float(get("gain_update_s")),
                                       window_s=float(get("gain_window_s")), settle_s=float(get("control_settle_s")),
                                       gain_margin=float(get("gain_margin")))
    if ctl == "predictive":
        from .predictor import PredictiveController

        return PredictiveController(**common, rate_hz=rate, order=int(get("predictor_order")),
                                    window_s=float(get("predictor_window_s")),
                                    update_s=float(get("predictor_update_s")),
                                    settle_s=float(get("control_settle_s")),
                                    regularisation=float(get("predictor_regularisation")),
                                    guard_ratio=float(get("predictor_guard_ratio")),
                                    guard_tau_s=float(get("predictor_guard_tau_s")),
                                    optimize_fallback_gains=(mode == "optimized"),
                                    gain_update_s=float(get("gain_update_s")),
                                    gain_window_s=float(get("gain_window_s")),
                                    gain_margin=float(get("gain_margin")))
    raise ValueError(f"xao.controller={ctl!r}: one of integrator, predictive")
