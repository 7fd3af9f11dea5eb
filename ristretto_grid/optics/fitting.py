"""The HODM's fitting floor: what of an OPD map the HODM cannot make.

The fit is the least-squares one over the pupil (weights: the pupil transmission, the inner
product of ``optics/modes.py``) with every live actuator and a global piston free:
``c, p = argmin || W^(1/2) (opd - 2 IF c - p) ||^2``. The actuators' part is solved as
``(G + lam) c = IF^T W opd / 2`` with ``G = IF^T W IF`` (``GaussianDM.fit_commands``) and a relative
Tikhonov term ``lam`` (:data:`FIT_REGULARISATION` x mean(diag G)) small enough that a map the HODM
can make (a sum of influence functions) is fitted to rounding; the piston (which no coupling and no
piston-removed RMS sees) is then projected out of the residual with the part of a constant map the
HODM cannot make (Gram-Schmidt), so the residual is the smallest piston-removed RMS any HODM
command leaves: the floor of any loop on that map.
"""
from __future__ import annotations

from typing import Any

import numpy as np

#: Relative Tikhonov term of the floor's fit: keeps the Cholesky factor of G defined while the fit
#: of a map in the HODM's range stays exact to 1e-9 relative (tests/test_fitting_floor.py).
FIT_REGULARISATION = 1e-10


def fit_opd_m(hodm: Any, opd_m: np.ndarray, regularisation: float = FIT_REGULARISATION) -> np.ndarray:
    """The HODM's least-squares fit [m OPD] of ``opd_m`` (n_px**2,) or (k, n_px**2), float64."""
    opd = np.asarray(opd_m, dtype=np.float64)
    c = hodm.fit_commands(opd, regularisation=regularisation)       # surface [m], (n_act,) or (k, n_act)
    F = hodm.influence.astype(np.float64)                           # surface per unit command
    return 2.0 * (F @ c.T).T                                        # OPD = 2 x surface


def fit_residual_m(hodm: Any, opd_m: np.ndarray, regularisation: float = FIT_REGULARISATION) -> np.ndarray:
    """What the HODM and a free piston cannot fit of ``opd_m`` (n_px**2,) or (k, n_px**2) [m],
    float64, same shape (module docstring)."""
    opd = np.asarray(opd_m, dtype=np.float64)
    r = opd - fit_opd_m(hodm, opd, regularisation)
    w = np.asarray(hodm.pupil.transmission, dtype=np.float64)
    one = np.ones(opd.shape[-1])
    u = one - fit_opd_m(hodm, one, regularisation)          # the piston the HODM cannot make
    uu = float((u * w) @ u)
    if uu > 0:
        r = r - np.multiply.outer((r * w) @ u / uu, u).reshape(r.shape)
    return r
