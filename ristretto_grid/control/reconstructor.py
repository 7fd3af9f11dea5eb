"""Loop-side storage of a reconstructor (command matrix): row-scaled 16-bit fixed point.

The frame loop's largest cost at ``fidelity=paper`` is the matrix-vector product of the
R-WFS reconstructor (1200 modes x 8292 signals): it is limited by memory bandwidth, not by
arithmetic (40 MB of float32 read per frame). Real-time AO computers halve that traffic by
storing the command matrix in 16 bits; this module does the same:

``R[i, j] ~= scale[i] * Q[i, j]`` with ``Q`` int16 and ``scale[i] = max_j |R[i, j]| / 32767``,
so every row keeps 15 bits of its own full range. The quantisation error of an entry is
uniform within +-scale/2, i.e. an RMS of ``max|R_i| / (32767 sqrt 12) = 8.8e-6 max|R_i|``:
a fixed (not time-varying) perturbation of the reconstructor, a relative error of the modal
estimates of order 1e-5 - 1e-4 (measured in ``tests/test_reconstructor.py``), four orders of
magnitude below the optical-gain uncertainty the loop already compensates. Products are
accumulated in float32, as the float32 BLAS path does.

``dtype="float32"`` keeps the float32 matrix and BLAS (``fidelity.reconstructor_dtype``).
The calibration (interaction matrix, pseudo-inverse) and the optical-gain probes always use
the float32 matrix; only the loop's per-frame product goes through this object.
"""
from __future__ import annotations

from typing import Optional

import numba
import numpy as np

DTYPES = ("int16", "float32")


@numba.njit(cache=True, fastmath=True)
def _matvec_int16(Q, scale, s, start, out):  # pragma: no cover - compiled
    """out[i] = scale[i] * sum_j Q[i, j] s[j] for i >= start (4 rows at a time: s read once)."""
    n, m = Q.shape
    i = start
    while i + 3 < n:
        a0 = np.float32(0.0)
        a1 = np.float32(0.0)
        a2 = np.float32(0.0)
        a3 = np.float32(0.0)
        for j in range(m):
            sj = s[j]
            a0 += np.float32(Q[i, j]) * sj
            a1 += np.float32(Q[i + 1, j]) * sj
            a2 += np.float32(Q[i + 2, j]) * sj
            a3 += np.float32(Q[i + 3, j]) * sj
        out[i] = a0 * scale[i]
        out[i + 1] = a1 * scale[i + 1]
        out[i + 2] = a2 * scale[i + 2]
        out[i + 3] = a3 * scale[i + 3]
        i += 4
    while i < n:
        acc = np.float32(0.0)
        for j in range(m):
            acc += np.float32(Q[i, j]) * s[j]
        out[i] = acc * scale[i]
        i += 1


class LoopMatrix:
    """A (n_out, n_in) matrix for the frame loop's matvec, stored as ``dtype`` (see module doc).

    ``matvec(x, start=0, out=None)`` returns ``M @ x`` as float32 (n_out,); rows before
    ``start`` are set to 0 and not computed (the B-WFS modes after the hand-over).
    """

    def __init__(self, matrix: np.ndarray, dtype: str = "int16"):
        if dtype not in DTYPES:
            raise ValueError(f"reconstructor dtype {dtype!r}: one of {', '.join(DTYPES)}")
        M = np.asarray(matrix)
        if M.ndim != 2:
            raise ValueError(f"a 2-D matrix is needed, got shape {M.shape}")
        if not np.all(np.isfinite(M)):
            raise ValueError("the matrix has non-finite entries")
        self.dtype = dtype
        self.shape = M.shape
        if dtype == "float32":
            self._M = np.ascontiguousarray(M, dtype=np.float32)
        else:
            amax = np.max(np.abs(M), axis=1).astype(np.float64)
            scale = np.where(amax > 0, amax / 32767.0, 1.0)
            self._Q = np.ascontiguousarray(np.rint(M / scale[:, None]), dtype=np.int16)
            self._scale = scale.astype(np.float32)

    @property
    def stored(self) -> np.ndarray:
        """The array the matvec reads every call (float32 matrix, or the int16 one): its bytes
        are the memory traffic of one product."""
        return self._M if self.dtype == "float32" else self._Q

    @property
    def nbytes(self) -> int:
        return int(self._M.nbytes if self.dtype == "float32" else self._Q.nbytes + self._scale.nbytes)

    def dense(self) -> np.ndarray:
        """The matrix the loop actually applies, float32 (for tests and diagnostics)."""
        if self.dtype == "float32":
            return self._M.copy()
        return self._Q.astype(np.float32) * self._scale[:, None]

    def matvec(self, x: np.ndarray, start: int = 0, out: Optional[np.ndarray] = None) -> np.ndarray:
        n, m = self.shape
        x = np.ascontiguousarray(x, dtype=np.float32)
        if x.shape != (m,):
            raise ValueError(f"vector of {x.shape} for a matrix of {self.shape}")
        if out is None:
            out = np.empty(n, dtype=np.float32)
        start = int(start)
        if start:
            out[:start] = 0.0
        if self.dtype == "float32":
            if start:
                np.dot(self._M[start:], x, out=out[start:])
            else:
                np.dot(self._M, x, out=out)
        else:
            _matvec_int16(self._Q, self._scale, x, start, out)
        return out
