"""Disturbances besides turbulence (SPEC section 5): the interface the frame loop calls.

A :class:`Disturbance` adds an achromatic OPD [m] to the pupil at time ``t_s`` [s]: the loop sums
``d.opd_m(t)`` over the list from :func:`build_disturbances` into the OPD it propagates at every
wavelength (R-WFS, B-WFS, science), in the pupil grid's pixel order (``optics/pupil.py``: flat
``(n_px**2,)``, x fastest). ``None`` means "contributes nothing now".

The models live in their own modules, with their equations:

* ``optics/lwe.py``: low-wind effect (petal, smooth, local cooling; Gauss-Markov coefficients);
* ``optics/vibration.py``: modal (tip/tilt, low-order Zernike) vibrations from a PSD.

Dead HODM actuators are not a disturbance object: the HODM holds them at ``dm.dead_value_m``
(``optics/dm.py``), so their OPD is in the DM's.

Common machinery (``optics/modal_series.py``, re-exported here): :class:`Disturbance` and
:class:`ModalSeries`, an OPD ``sum_i a_i(t) B_i`` from a basis and coefficient samples on a
uniform time grid.

Random streams: :func:`build_disturbances` draws exactly 2 child seeds from ``rng`` (one per
disturbance type, whether enabled or not), so the LWE realisation does not depend on whether
vibrations are on. Give it a generator dedicated to disturbances (the loop uses
``SeedSequence(cfg.seed, spawn_key=(7921,))``) so the turbulence and noise streams are unchanged.
"""
from __future__ import annotations

from typing import Any, List

import numpy as np

from ..config import LweConfig, VibrationConfig
from .lwe import LowWindEffect
from .modal_series import MARGIN_FRAMES, Disturbance, ModalSeries, n_samples  # noqa: F401  (the interface)
from .vibration import Vibration


def build_disturbances(lwe: LweConfig, vibration: VibrationConfig, rate_hz: float, pupil: Any, hodm: Any,
                       duration_s: float, rng: np.random.Generator) -> List[Disturbance]:
    """The enabled disturbances of a run's ``lwe`` and ``vibration`` blocks, empty when none.

    ``rate_hz``: the loop's frame rate (series are generated over ``duration_s``, the run's
    simulated time, at the frame step ``1 / rate_hz``); ``pupil``: the run's
    :class:`~ristretto_grid.optics.pupil.Pupil`; ``hodm``: the instrument's HODM (the smooth LWE
    mode is its least-squares fit); ``rng``: a generator dedicated to the disturbances (2 child
    seeds drawn from it, see the module docstring).
    """
    seeds = rng.integers(0, 2 ** 63 - 1, size=2)
    dt_s = 1.0 / float(rate_hz)
    out: List[Disturbance] = []
    if lwe.enabled:
        out.append(LowWindEffect.from_config(lwe, pupil, hodm, duration_s, dt_s, np.random.default_rng(seeds[0])))
    if vibration.enabled:
        out.append(Vibration(vibration, pupil, duration_s, dt_s, np.random.default_rng(seeds[1])))
    return out
