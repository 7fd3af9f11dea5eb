"""The loop's int16 storage of the reconstructors (ristretto_grid/control/reconstructor.py)."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.control.reconstructor import LoopMatrix


def _matrix(rng, n=203, m=517):
    # rows of very different magnitudes (as modal reconstructor rows are), m OPD per signal unit
    return (rng.standard_normal((n, m)) * np.logspace(-9, -6, n)[:, None]).astype(np.float32)


def test_int16_matvec_is_accurate_to_the_row_quantisation():
    # entry error uniform within +-scale/2, scale = max|R_i| / 32767: the error of
    # (R s)_i has RMS max|R_i| |s| / (32767 sqrt 12); bound at 6 sigma, per row
    rng = np.random.default_rng(1)
    R = _matrix(rng)
    s = rng.standard_normal(R.shape[1]).astype(np.float32)
    L = LoopMatrix(R, "int16")
    exact = R.astype(np.float64) @ s.astype(np.float64)
    got = L.matvec(s)
    assert got.dtype == np.float32 and got.shape == (R.shape[0],)
    sigma = np.abs(R).max(axis=1) * np.linalg.norm(s) / (32767 * np.sqrt(12))
    assert np.all(np.abs(got - exact) < 6 * sigma + 1e-6 * np.abs(exact))
    # and relative to each row's output: ~1e-4 or better
    assert np.median(np.abs(got - exact) / np.abs(exact)) < 1e-4
    assert L.nbytes < 0.51 * R.nbytes


@pytest.mark.parametrize("dtype", ["int16", "float32"])
def test_rows_before_start_are_zero_and_others_unchanged(dtype):
    rng = np.random.default_rng(2)
    R = _matrix(rng)
    s = rng.standard_normal(R.shape[1]).astype(np.float32)
    L = LoopMatrix(R, dtype)
    full = L.matvec(s)
    out = np.full(R.shape[0], 7.0, dtype=np.float32)
    part = L.matvec(s, start=50, out=out)
    assert part is out
    assert np.all(part[:50] == 0)
    np.testing.assert_allclose(part[50:], full[50:], rtol=1e-6, atol=1e-6 * np.abs(full).max())
    np.testing.assert_allclose(L.dense() @ s, full, rtol=1e-4, atol=1e-5 * np.abs(full).max())
    if dtype == "float32":
        assert np.array_equal(L.dense(), R)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="dtype"):
        LoopMatrix(np.ones((2, 2)), "float16")
    with pytest.raises(ValueError, match="non-finite"):
        LoopMatrix(np.array([[1.0, np.nan]]))
    with pytest.raises(ValueError, match="vector"):
        LoopMatrix(np.ones((2, 3))).matvec(np.ones(2))
    # an all-zero row stays exactly zero
    L = LoopMatrix(np.vstack([np.zeros(5), np.arange(5.0)]))
    y = L.matvec(np.ones(5, np.float32))
    assert y[0] == 0 and abs(y[1] - 10) < 1e-4 * 10
