"""The LWE fitting floor of a run: the best any loop could do on its low-wind effect.

At each PIAAN coupling sample (the frames and cadence of ``rho_star``), the LWE OPD alone is
fitted by the HODM (least squares over the pupil, ``optics/fitting.py``) and its fit residual is
measured: its piston-removed pupil RMS (``lwe_fit_residual_nm``, the RMS over the averaging
window) and its star leak through the PIAAN (``rho_star_lwe_fit``, per fiber and science
wavelength, the mean of the instantaneous couplings as ``rho_star``). The turbulence and the
loop do not enter: it is the floor of ``rho_star`` on that LWE. Made only for runs with a
low-wind effect (:meth:`LweFloorAccumulator.for_disturbances`).
"""
from __future__ import annotations

import math
from typing import Any, Dict, Optional, Sequence

import numpy as np

from ..optics.lwe import LowWindEffect
from ..record import N_FIBERS


class LweFloorAccumulator:
    """``add(frame)`` / ``result()`` like control/accumulators.py; reads only ``frame.k``, ``t_s``
    and ``averaging`` (it makes its own OPD: it never needs the science rows)."""

    def __init__(self, inst: Any, fit_residual: Any, every: int):
        self.series = fit_residual                  # ModalSeries: the LWE's fit residual [m]
        self.every = max(1, int(every))
        self.w = inst.pupil_weights.astype(np.float32)
        self.ifu = inst.ifu
        rows = inst.rows
        self.k_sci32 = (2 * np.pi / np.asarray(rows.wavelengths_m))[rows.science, None].astype(np.float32)
        self.phase = np.empty((rows.n_science, inst.pupil.n_px ** 2), dtype=np.float32)
        self.star = np.zeros((N_FIBERS, rows.n_science))
        self.var_acc = 0.0
        self.n = 0

    @classmethod
    def for_disturbances(cls, inst: Any, disturbances: Sequence[Any], every: int) -> Optional["LweFloorAccumulator"]:
        """The floor of the run's low-wind effect (None: the run has none)."""
        lwe = [d for d in disturbances if isinstance(d, LowWindEffect)]
        if not lwe:
            return None
        return cls(inst, lwe[0].fit_residual(inst.hodm), every)

    def wants_science(self, k: int, averaging: bool) -> bool:
        return False

    def add(self, f: Any) -> None:
        if not (f.averaging and f.k % self.every == 0):
            return
        r = self.series.opd_m(f.t_s)
        mean = float(self.w @ r)
        self.var_acc += max(float(self.w @ (r * r)) - mean * mean, 0.0)
        if self.ifu is not None:
            np.multiply(r[None, :], self.k_sci32, out=self.phase)
            self.star += self.ifu.couple(self.phase)[0]
        self.n += 1

    def result(self) -> Dict[str, Any]:
        if not self.n:
            return {}
        out: Dict[str, Any] = {"lwe_fit_residual_nm": math.sqrt(self.var_acc / self.n) * 1e9}
        if self.ifu is not None:
            out["rho_star_lwe_fit"] = self.star / self.n
        return out
