"""Calibration in parallel: mode batches in forked processes give the same matrices as one
process (bit for bit), a batch split gives the same columns as one batch, the faster
windowed accumulation and in-place propagation of the pyramid's linear response give the
numbers of the previous code, the Gram reconstructor equals the SVD one to float32 rounding,
and cache entries are written atomically."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

from ristretto_grid import cache as rcache
from ristretto_grid.control import calibration as cal
from ristretto_grid.optics.pupil import make_pupil
from ristretto_grid.wfs import base as wbase
from ristretto_grid.wfs.pyramid import PyramidWFS
from ristretto_grid.wfs.zernike import ZernikeWFS

LAM_R = 1600e-9
two_cpus = pytest.mark.skipif(cal.usable_cpus() < 2 or not hasattr(os, "fork"),
                              reason="needs 2 usable CPUs and os.fork")


@pytest.fixture(scope="module")
def pupil32():
    return make_pupil(32)


def _modes(pupil, n, seed=0):
    """``n`` smooth random OPD shapes (unit RMS on the pupil) [dimensionless]."""
    rng = np.random.default_rng(seed)
    x = np.asarray(pupil.grid.x) / 8.0
    y = np.asarray(pupil.grid.y) / 8.0
    out = []
    for _ in range(n):
        fx, fy, ph = rng.uniform(-4, 4), rng.uniform(-4, 4), rng.uniform(0, 2 * np.pi)
        out.append(np.cos(2 * np.pi * (fx * x + fy * y) + ph) + 0.3 * rng.standard_normal(x.size))
    m = np.array(out)
    m /= np.sqrt(np.mean(m ** 2, axis=1, keepdims=True))
    return np.ascontiguousarray(m, dtype=np.float32)


# --------------------------------------------------------------------------- batches and jobs
@pytest.mark.parametrize("n_cols,k", [(10, 3), (1200, 2), (5, 8), (0, 2), (7, 1)])
def test_column_batches_cover_the_columns_once_in_order(n_cols, k):
    b = cal.column_batches(n_cols, k)
    assert len(b) == max(1, min(k, n_cols))
    assert b[0][0] == 0 and b[-1][1] == n_cols
    assert all(b[i][1] == b[i + 1][0] for i in range(len(b) - 1))
    sizes = [hi - lo for lo, hi in b]
    assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)


def test_column_batches_reject_bad_input():
    with pytest.raises(ValueError):
        cal.column_batches(10, 0)
    with pytest.raises(ValueError):
        cal.column_batches(-1, 2)


def test_calibration_jobs_reads_the_environment(monkeypatch):
    cpus = cal.usable_cpus()
    monkeypatch.delenv(cal.JOBS_ENV, raising=False)
    assert cal.calibration_jobs() == cpus
    monkeypatch.setenv(cal.JOBS_ENV, "1")
    assert cal.calibration_jobs() == 1
    monkeypatch.setenv(cal.JOBS_ENV, str(cpus + 7))
    assert cal.calibration_jobs() == cpus                 # never more than the usable CPUs
    assert cal.calibration_jobs(1) == 1                    # an explicit value wins
    monkeypatch.setenv(cal.JOBS_ENV, "two")
    with pytest.raises(ValueError, match="RISTRETTO_CALIB_JOBS"):
        cal.calibration_jobs()
    with pytest.raises(ValueError):
        cal.calibration_jobs(0)


def test_sweep_and_calibration_agree_on_the_variable_name():
    from ristretto_grid.grid import sweeper

    assert sweeper.CALIB_JOBS_ENV == cal.JOBS_ENV


def _columns(lo, hi, n_rows=37):
    """Column j: a pseudo-random vector seeded by j (any batch split gives the same)."""
    return np.stack([np.random.default_rng(j).standard_normal(n_rows) for j in range(lo, hi)],
                    axis=1).astype(np.float32)


@two_cpus
def test_parallel_columns_equals_one_process():
    want = _columns(0, 11)
    got = cal.parallel_columns(_columns, 37, 11, jobs=2)
    assert got.dtype == np.float32 and got.flags.c_contiguous
    np.testing.assert_array_equal(got, want)


@two_cpus
def test_a_failed_batch_is_reported_and_recomputed():
    parent = os.getpid()

    def flaky(lo, hi):
        if os.getpid() != parent:                 # every forked batch fails
            raise RuntimeError("batch lost")
        return _columns(lo, hi)

    with pytest.warns(RuntimeWarning, match="recomputed"):
        got = cal.parallel_columns(flaky, 37, 11, jobs=2)
    np.testing.assert_array_equal(got, _columns(0, 11))


def test_an_error_in_this_process_propagates():
    def bad(lo, hi):
        raise ValueError("no")

    with pytest.raises(ValueError, match="no"):
        cal.parallel_columns(bad, 3, 4, jobs=2)


# --------------------------------------------------------------------------- sensors
@two_cpus
@pytest.mark.parametrize("make", [
    lambda p: PyramidWFS(p, LAM_R, n_subap=16),
    lambda p: PyramidWFS(p, LAM_R, n_subap=16, modulation_lod=2.0, modulation_steps=13),
    lambda p: ZernikeWFS(p, 925e-9, n_subap=16),
])
def test_push_pull_in_two_processes_is_bit_identical(pupil32, make):
    wfs = make(pupil32)
    modes = _modes(pupil32, 9)
    amp = cal.push_pull_amplitude_m(wfs.wavelength_m)
    D1 = cal.interaction_matrix(wfs, modes, amp, jobs=1)
    D2 = cal.interaction_matrix(wfs, modes, amp, jobs=2)
    assert D1.shape == (wfs.n_signals, 9) and np.abs(D1).max() > 0
    np.testing.assert_array_equal(D1, D2)


def _linear_response_reference(wfs, modes):
    """The pyramid's linear response as the previous code computed it (gathered window rows,
    ``_accumulate_windows``): the optimised one must give the same numbers."""
    n = wfs.n_px
    refs = []
    for lam, w, masks in zip(wfs.wavelengths_m, wfs.weights, wfs._masks):
        e0 = np.empty((n, n), dtype=np.complex64)
        wbase.pupil_field(wfs._t, np.zeros(n * n), 2 * math.pi / lam, e0)
        F0 = wfs._spectrum(e0)
        refs.append((2 * math.pi / lam, float(w) / (len(masks) * wfs._flux), e0,
                     [wfs._windowed_fields(F0, m) for m in masks]))
    ref = wfs.image(np.zeros(n * n), windows_only=True)
    Iv = np.take(ref.ravel(), wfs.valid_index).astype(np.float64)
    S = Iv.sum()
    D = np.empty((wfs.n_signals, modes.shape[0]), dtype=np.float32)
    dimg = np.zeros(wfs.detector_shape)
    for i in range(modes.shape[0]):
        dimg[:] = 0.0
        m = modes[i].reshape(n, n)
        for (k, scale, e0, E0s), masks in zip(refs, wfs._masks):
            dF = wfs._spectrum((1j * k * m * e0).astype(np.complex64))
            for mask, E0 in zip(masks, E0s):
                dE = wfs._windowed_fields(dF, mask)
                wbase._accumulate_windows(E0, dE, wfs._win_row0, wfs._win_oy, wfs._win_ox,
                                          wfs.n_subap, wfs.bin, 2.0 * scale, dimg)
        dIv = np.take(dimg.ravel(), wfs.valid_index)
        D[:, i] = wfs._norm * (dIv / S - Iv * (dIv.sum() / (S * S)))
    return D


@pytest.mark.parametrize("kw", [dict(modulation_lod=0.0), dict(modulation_lod=3.0, modulation_steps=19),
                                dict(modulation_lod=2.0, modulation_steps=13,
                                     polychromatic_wavelengths_m=[1500e-9, 1600e-9, 1700e-9]),
                                dict(modulation_lod=2.0, modulation_steps=13, sides=4)])
def test_linear_response_unchanged_and_independent_of_the_batch_split(pupil32, kw):
    wfs = PyramidWFS(pupil32, LAM_R, n_subap=16, **kw)
    modes = _modes(pupil32, 7)
    D = wfs.linear_response(modes)
    np.testing.assert_array_equal(D, _linear_response_reference(wfs, modes))
    split = np.concatenate([wfs.linear_response(modes[:3]), wfs.linear_response(modes[3:5]),
                            wfs.linear_response(modes[5:])], axis=1)
    np.testing.assert_array_equal(D, split)


@two_cpus
def test_modulated_linear_response_in_two_processes_is_bit_identical(pupil32):
    wfs = PyramidWFS(pupil32, LAM_R, n_subap=16, modulation_lod=3.0, modulation_steps=19)
    modes = _modes(pupil32, 8)
    D = cal.parallel_columns(lambda lo, hi: wfs.linear_response(modes[lo:hi]), wfs.n_signals, 8, jobs=2)
    np.testing.assert_array_equal(D, wfs.linear_response(modes))


@pytest.mark.parametrize("b", [1, 2, 3])
def test_row_offset_accumulation_equals_the_windowed_one(b):
    # _accumulate_windows_rows (field0 rows at row0_0, field rows at row0_1; a b == 2 fast path)
    # gives exactly _accumulate_windows on the same rows
    rng = np.random.default_rng(b)
    n_sub, rows = 5, 3 * 5 * b
    f0 = (rng.standard_normal((rows, 40 * b)) + 1j * rng.standard_normal((rows, 40 * b))).astype(np.complex64)
    f1 = (rng.standard_normal((rows, 40 * b)) + 1j * rng.standard_normal((rows, 40 * b))).astype(np.complex64)
    row0 = np.array([0, n_sub * b, 2 * n_sub * b], dtype=np.intp)
    oy = np.array([1, 9, 9], dtype=np.intp)
    ox = np.array([0, 13, 30], dtype=np.intp)
    want = np.zeros((20, 40))
    got = np.zeros((20, 40))
    big = np.zeros((rows + 7, 40 * b), dtype=np.complex64)       # field1 placed 7 rows lower
    big[7:] = f1
    for _ in range(2):
        wbase._accumulate_windows(f0, f1, row0, oy, ox, n_sub, b, 0.37, want)
        wbase._accumulate_windows_rows(f0, row0, big, row0 + 7, oy, ox, n_sub, b, 0.37, got)
    assert np.abs(want).max() > 0
    np.testing.assert_array_equal(got, want)


# --------------------------------------------------------------------------- reconstructor
@pytest.mark.parametrize("shape", [(300, 40), (40, 60)])
@pytest.mark.parametrize("reg", [None, 0.05])
def test_gram_reconstructor_equals_the_svd_one(shape, reg):
    # singular values spread over 1e-5 .. 1: the cut at rcond = 1e-3 drops some; the Gram
    # eigen-decomposition gives the SVD's R to float32 rounding (bound 1e-6 of the largest)
    rng = np.random.default_rng(3)
    m, n = shape
    k = min(m, n)
    U, _ = np.linalg.qr(rng.standard_normal((m, k)))
    V, _ = np.linalg.qr(rng.standard_normal((n, k)))
    s = np.logspace(0, -5, k)
    D = ((U * s) @ V.T).astype(np.float32)
    Rs = cal.reconstructor(D, rcond=1e-3, regularisation=reg, method="svd")
    Rg = cal.reconstructor(D, rcond=1e-3, regularisation=reg)
    assert Rg.dtype == np.float32 and Rg.shape == (n, m)
    assert np.abs(Rg - Rs).max() <= 1e-6 * np.abs(Rs).max()
    if reg is None:    # a pseudo-inverse on the kept directions: R D = projector of rank #kept
        kept = int(np.sum(np.linalg.svd(D.astype(np.float64), compute_uv=False) > 1e-3 * s[0]))
        assert abs(np.trace(Rg.astype(np.float64) @ D) - kept) < 1e-3
    with pytest.raises(ValueError):
        cal.reconstructor(D, method="qr")


# --------------------------------------------------------------------------- calibrate_wfs + cache
@two_cpus
def test_calibrate_wfs_same_matrices_serial_and_parallel(pupil32, tmp_path, monkeypatch):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path))
    wfs = PyramidWFS(pupil32, LAM_R, n_subap=16, modulation_lod=2.0, modulation_steps=13)
    modes = _modes(pupil32, 10)
    one = cal.calibrate_wfs("t", wfs, modes, LAM_R, {"case": 1}, use_cache=False, method="linear", jobs=1)
    two = cal.calibrate_wfs("t", wfs, modes, LAM_R, {"case": 1}, use_cache=True, method="linear", jobs=2)
    assert int(one["calibration_jobs"]) == 1 and int(two["calibration_jobs"]) == 2
    np.testing.assert_array_equal(one["D"], two["D"])
    np.testing.assert_array_equal(one["R"], two["R"])
    again = cal.calibrate_wfs("t", wfs, modes, LAM_R, {"case": 1}, method="linear", jobs=2)   # from the cache
    np.testing.assert_array_equal(again["D"], two["D"])
    assert float(again["calibration_s"]) == float(two["calibration_s"])
    assert [p.name for p in tmp_path.iterdir()] == [p.name for p in tmp_path.glob("calib-t-*.npz")]


def test_cache_entries_are_written_atomically(tmp_path, monkeypatch):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path))
    monkeypatch.delenv("RISTRETTO_NO_CACHE", raising=False)
    arrays = {"a": np.arange(1000.0), "b": np.ones((3, 4), dtype=np.float32)}
    real_savez, real_replace = np.savez, os.replace
    seen = []

    def dying_savez(target, **kw):    # writes part of the file, then the process "dies"
        if hasattr(target, "write"):  # an open file (cache.py writes through os.fdopen)
            target.write(b"PK\x03\x04 partial")
        else:
            with open(target, "wb") as f:
                f.write(b"PK\x03\x04 partial")
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", dying_savez)
    with pytest.raises(OSError, match="disk full"):
        rcache.cached_arrays("t", {"k": 1}, lambda: arrays)
    assert list(tmp_path.iterdir()) == []                  # no partial entry, no temporary left

    def watching_replace(src, dst):   # the entry appears only by a rename of a complete file
        seen.append((str(src), str(dst)))
        with np.load(src) as f:
            assert set(f.files) == {"a", "b"}
        return real_replace(src, dst)

    monkeypatch.setattr(np, "savez", real_savez)
    monkeypatch.setattr(os, "replace", watching_replace)
    got = rcache.cached_arrays("t", {"k": 1}, lambda: arrays)
    (src, dst), = seen
    assert os.path.dirname(src) == os.path.dirname(dst) == str(tmp_path)   # same file system
    assert [p.name for p in tmp_path.iterdir()] == [os.path.basename(dst)]
    np.testing.assert_array_equal(got["a"], arrays["a"])

    def never(): raise AssertionError("rebuilt although cached")
    np.testing.assert_array_equal(rcache.cached_arrays("t", {"k": 1}, never)["b"], arrays["b"])
