"""A run is a function of its config: not of what ran before it in the process, of the cache's
state, or of the caller's BLAS thread count."""
from __future__ import annotations

import numpy as np
from threadpoolctl import threadpool_limits

from ristretto_grid.config import compose, resolve
from ristretto_grid.instrument import _MEMO as instrument_memo
from ristretto_grid.instrument import Instrument
from ristretto_grid.simulate import simulate

# a small instrument (64 px, 300 modes) so that it can be built twice without the cache
SMALL = ["fidelity.pupil_px=64", "fidelity.n_subap=32", "fidelity.hodm_actuators=25", "fidelity.n_modes=300",
         "xao.bwfs.last_mode=60", "xao.bootstrap_modes=300"]
SHORT = ["duration_s=0.03", "xao.t_switch_s=0.015"]
TIMING = {"wall_s", "ms_per_frame", "calibration_s"}


def _numbers(ds):
    return {k: ds[k].values for k in ds.data_vars if k not in TIMING}


def _assert_same_record(a, b):
    na, nb = _numbers(a), _numbers(b)
    assert na.keys() == nb.keys()
    for k in na:
        if na[k].dtype.kind in "fc":
            np.testing.assert_array_equal(na[k], nb[k], err_msg=k)
        else:
            assert np.array_equal(na[k].astype(str), nb[k].astype(str)), k


def test_instrument_bits_do_not_depend_on_the_callers_blas_threads(monkeypatch):
    """Two BLAS threads split the reconstructor's eigen-decomposition differently from one, and
    the closed loop amplifies the last bits: the instrument is built with one thread whoever
    calls it (and so is every cache entry)."""
    monkeypatch.setenv("RISTRETTO_NO_CACHE", "1")
    with threadpool_limits(2):
        two = Instrument.build(compose(SMALL), use_memo=False)
    with threadpool_limits(1):
        one = Instrument.build(compose(SMALL), use_memo=False)
    np.testing.assert_array_equal(two.modes, one.modes)
    for name in ("rwfs", "bwfs", "bootstrap"):
        np.testing.assert_array_equal(getattr(two, name).reconstructor, getattr(one, name).reconstructor,
                                      err_msg=name)
        np.testing.assert_array_equal(getattr(two, name).interaction_matrix,
                                      getattr(one, name).interaction_matrix, err_msg=name)


def test_a_run_does_not_depend_on_how_or_after_what_its_instrument_was_built(tmp_path, monkeypatch):
    """Two instruments that differ only in the PIAAN decimation run the same loop. One is built
    in this process with two BLAS threads and no cache, the other from cache entries that a
    one-thread writer (a sweep worker) left: their loops must still be bit-identical, and a run
    repeated after a run of another configuration gives the same record."""
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path / "cache"))
    a = SMALL + SHORT + ["seed=3"]
    b = a + ["piaan.decimation=2"]                  # another instrument id, the same loop
    for cfg in (a, b):
        instrument_memo.pop(resolve(compose(cfg)).instrument_id, None)
    monkeypatch.setenv("RISTRETTO_NO_CACHE", "1")
    with threadpool_limits(2):
        Instrument.build(compose(a))                # kept in the process's instrument memo
    monkeypatch.delenv("RISTRETTO_NO_CACHE")
    with threadpool_limits(1):
        Instrument.build(compose(b))                # its calibration written by a one-thread writer
    ra, rb = simulate(compose(a)), simulate(compose(b))
    assert str(ra["status"].values) == "ok"
    for k in ("wfe_nm_t", "wfe_low_order_nm_t", "mode_residual_var", "gain_rwfs", "gain_bwfs", "psf_730"):
        np.testing.assert_array_equal(ra[k].values, rb[k].values, err_msg=k)
    other = simulate(compose(SMALL + SHORT + ["condition=p90", "seed=5", "piaan.gaussian_width=1.1"]))
    assert str(other["status"].values) == "ok"
    _assert_same_record(ra, simulate(compose(a)))
    with threadpool_limits(2):                       # the caller's thread count does not reach the run
        _assert_same_record(ra, simulate(compose(a)))


def test_fourier_run_does_not_depend_on_the_cache_state(tmp_path, monkeypatch):
    """The Fourier model's coupling tables built in this process (cold cache) or read back
    (warm cache): the same record."""
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path / "cache"))
    cold = simulate(compose(["model=fourier"]))
    warm = simulate(compose(["model=fourier"]))
    with threadpool_limits(2):
        threads = simulate(compose(["model=fourier"]))
    for k in ("rho_star", "rho_planet", "strehl"):
        if k in cold:
            np.testing.assert_array_equal(cold[k].values, warm[k].values, err_msg=k)
            np.testing.assert_array_equal(cold[k].values, threads[k].values, err_msg=k)


def test_a_record_carries_the_digests_of_the_calibration_it_used(tmp_path, monkeypatch):
    """Provenance: each cache entry the run's instrument was built from, by key and content
    digest, equal to the digest stored in the entry on disk."""
    import json

    from ristretto_grid import cache

    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path / "cache"))
    spec = resolve(compose(SMALL + ["duration_s=0.005", "piaan.gaussian_width=0.95"]))
    instrument_memo.pop(spec.instrument_id, None)
    rec = simulate(spec)
    used = json.loads(rec.attrs["calibration_digests"])
    assert {k.split("-")[0] for k in used} >= {"kl", "calib"}
    assert sum(k.startswith("calib-") for k in used) == 3          # R-WFS, B-WFS, bootstrap sensor
    for key, digest in used.items():
        assert cache.stored_digest(tmp_path / "cache" / f"{key}.npz") == digest, key
