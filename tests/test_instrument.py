"""The loop's fast operators of the Instrument agree with the reference ones (fidelity=quick)."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import compose
from ristretto_grid.instrument import Instrument
from ristretto_grid.simulate import simulate


@pytest.fixture(scope="module")
def inst():
    return Instrument.build(compose([]))


def test_fast_psf_is_the_mft_psf(inst):
    # separable complex64 MFT vs hcipy's MatrixFourierTransform: same image to float32 rounding
    ph = (np.random.default_rng(0).standard_normal(inst.pupil.n_px ** 2) * 0.5).astype(np.float32)
    ref, fast = inst.psf.image(ph), inst.psf.image_fast(ph)
    assert fast.shape == ref.shape
    assert np.abs(fast - ref).max() < 1e-5 * ref.max()
    # normalised to the unaberrated peak: 1 for a flat wavefront
    assert inst.psf.image_fast(np.zeros_like(ph)).max() == pytest.approx(1.0, rel=1e-5)


def test_loop_matrices_match_the_float32_ones(inst):
    rng = np.random.default_rng(1)
    opd = (rng.standard_normal(inst.pupil.n_px ** 2) * 50e-9).astype(np.float32)
    p, pf = inst.projection.coefficients(opd), inst.projection.coefficients_fast(opd)
    assert np.abs(pf - p).max() < 1e-4 * np.abs(p).max()
    s = inst.rwfs.sensor.measure(opd.astype(np.float64))
    m, mf = inst.rwfs.reconstructor @ s, inst.rwfs.loop_matrix.matvec(s)
    assert np.abs(mf - m).max() < 1e-4 * np.abs(m).max()


def test_int16_reconstructor_changes_a_run_by_less_than_its_quantisation():
    # noise off, turbulence on: the int16 and float32 loops follow the same trajectory; the
    # residual WFE agrees to 1e-4 (the relative matvec error is ~1e-5, tests above)
    over = ["noise.enabled=false", "duration_s=0.04", "xao.bwfs.enabled=false", "piaan.enabled=false"]
    a = simulate(compose(over))
    b = simulate(compose(over + ["fidelity.reconstructor_dtype=float32"]))
    assert str(a.status.values) == str(b.status.values) == "ok"
    assert float(a.wfe_nm) == pytest.approx(float(b.wfe_nm), rel=1e-4)
