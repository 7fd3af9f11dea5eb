"""Interaction and command matrices of the wavefront sensors on the KL modes.

Interaction matrix D (n_signals x n_modes): push-pull of each KL mode at a small amplitude
in the linear regime, D[:, i] = (s(+a m_i) - s(-a m_i)) / (2 a), with ``a`` in metres of
OPD (so D is in signal units per metre of modal OPD RMS). Reconstructor R (n_modes x
n_signals): truncated pseudo-inverse (singular values below ``rcond`` x the largest are
dropped) or Tikhonov-regularised inverse. Both are float32 and cached on disk, keyed by a
hash of everything they depend on (the instrument config and the modal basis).
"""
from __future__ import annotations

import time
from typing import Any, Dict, Optional

import numpy as np

from ..cache import cached_arrays


def push_pull_amplitude_m(wavelength_m: float, phase_rad: float = 0.01) -> float:
    """Push-pull amplitude [m OPD RMS] giving ``phase_rad`` RMS at the WFS wavelength."""
    return phase_rad * wavelength_m / (2 * np.pi)


def interaction_matrix(wfs: Any, modes: np.ndarray, amplitude_m: float,
                       progress: Optional[Any] = None) -> np.ndarray:
    """Push-pull interaction matrix of ``wfs`` on ``modes`` (n_modes x n_px**2, OPD m)."""
    n_modes = modes.shape[0]
    D = np.empty((wfs.n_signals, n_modes), dtype=np.float32)
    opd = np.empty(modes.shape[1], dtype=np.float64)
    for i in range(n_modes):
        np.multiply(modes[i], amplitude_m, out=opd)
        sp = wfs.measure(opd)
        np.negative(opd, out=opd)
        sm = wfs.measure(opd)
        D[:, i] = (sp - sm) / (2 * amplitude_m)
        if progress is not None:
            progress(i + 1, n_modes)
    return D


def reconstructor(D: np.ndarray, rcond: float = 1e-3, regularisation: Optional[float] = None) -> np.ndarray:
    """Modal reconstructor from an interaction matrix.

    ``regularisation=None``: truncated pseudo-inverse (relative singular-value cut ``rcond``).
    ``regularisation=alpha``: Tikhonov, R = (D^T D + alpha^2 s_max^2 I)^-1 D^T.
    """
    D64 = np.asarray(D, dtype=np.float64)
    U, s, Vt = np.linalg.svd(D64, full_matrices=False)
    if regularisation is None:
        keep = s > rcond * s[0]
        inv = np.zeros_like(s)
        inv[keep] = 1.0 / s[keep]
    else:
        lam = (regularisation * s[0]) ** 2
        inv = s / (s ** 2 + lam)
    R = (Vt.T * inv) @ U.T
    return R.astype(np.float32)


def calibrate_wfs(name: str, wfs: Any, modes: np.ndarray, wavelength_m: float,
                  cache_inputs: Dict[str, Any], rcond: float = 1e-3,
                  use_cache: bool = True, method: str = "push-pull") -> Dict[str, np.ndarray]:
    """Interaction matrix ``D``, reconstructor ``R`` and ``calibration_s`` for one WFS (cached).

    ``method="push-pull"`` (the R-WFS and B-WFS): +-0.01 rad pokes of each mode.
    ``method="linear"``: the sensor's exact first-order response (``wfs.linear_response``; the
    pyramid has it), which push-pull approximates to O(0.01^2) = 1e-4 relative (measured in
    ``tests/test_wfs.py``) at half the cost: used for the 32-point modulated bootstrap sensor.
    """
    if method not in ("push-pull", "linear"):
        raise ValueError(f"method={method!r}: push-pull | linear")

    def build() -> Dict[str, np.ndarray]:
        t0 = time.perf_counter()
        amp = push_pull_amplitude_m(wavelength_m)
        D = interaction_matrix(wfs, modes, amp) if method == "push-pull" else wfs.linear_response(modes)
        R = reconstructor(D, rcond=rcond)
        return {"D": D, "R": R, "calibration_s": np.array(time.perf_counter() - t0)}

    inputs = dict(cache_inputs)
    inputs.update({"wfs": name, "n_modes": int(modes.shape[0]), "rcond": float(rcond),
                   "method": "push-pull-0.01rad-v1" if method == "push-pull" else "linear-v1"})
    return cached_arrays(f"calib-{name}", inputs, build, enabled=use_cache)
