"""The HODM's fitting floor (optics/fitting.py) and the LWE floor of a run (control/fitting_floor.py)."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import LweConfig, LweModeConfig
from ristretto_grid.optics import lwe as L
from ristretto_grid.optics.dm import HODM
from ristretto_grid.optics.fitting import fit_residual_m
from ristretto_grid.optics.pupil import make_pupil


@pytest.fixture(scope="module")
def dm():
    return HODM(make_pupil(48), n_across=17)


def _rms(pupil, x):
    w = np.asarray(pupil.transmission, dtype=np.float64)
    w = w / w.sum()
    m = x @ w
    return np.sqrt(np.maximum((x * x) @ w - m * m, 0.0))


def test_floor_of_a_sum_of_influence_functions_is_zero_to_rounding(dm):
    """A random command's OPD (a sum of influence functions) is fitted exactly: residual RMS
    < 1e-7 of the map's (the float32 storage of the IFs; measured 2e-8 on 96 px / 41 x 41)."""
    c = np.random.default_rng(3).standard_normal(dm.n_act) * 50e-9
    opd = 2.0 * (dm.influence.astype(np.float64) @ c)
    r = fit_residual_m(dm, opd)
    assert _rms(dm.pupil, r) < 1e-7 * _rms(dm.pupil, opd), (_rms(dm.pupil, r), _rms(dm.pupil, opd))


def test_floor_of_a_petal_piston_is_the_spider_discontinuity(dm):
    """A quadrant piston is not in the HODM's range: a floor of a few % of its RMS, > 1e-3 (the fit
    smooths the step across the spiders), and the fit of its HODM fit (smooth LWE) is exact."""
    petal = L.petal_basis(dm.pupil, (0,), ("piston",))[0] * 100e-9
    r = fit_residual_m(dm, petal)
    rel = _rms(dm.pupil, r) / _rms(dm.pupil, petal)
    assert 1e-3 < rel < 0.3, rel
    smooth = petal - r
    assert _rms(dm.pupil, fit_residual_m(dm, smooth)) < 1e-6 * _rms(dm.pupil, petal)


def test_lwe_fit_residual_series_is_the_fit_of_the_lwe_opd(dm):
    """The floor's series (fit of each basis map, same coefficients) equals the fit of the OPD at t."""
    lw = LweConfig(enabled=True, modes=[LweModeConfig(kind="petal", amplitude_m=200e-9, terms=["piston", "tip"]),
                                        LweModeConfig(kind="cooling", amplitude_m=100e-9)], cooling_width_m=0.2)
    lwe = L.LowWindEffect.from_config(lw, dm.pupil, dm, 0.01, 1e-3, np.random.default_rng(0))
    series = lwe.fit_residual(dm)
    for t in (0.0, 0.0035, 0.008):
        direct = fit_residual_m(dm, lwe.opd_m(t).astype(np.float64))
        got = series.opd_m(t).astype(np.float64)
        assert _rms(dm.pupil, got - direct) < 1e-5 * _rms(dm.pupil, direct)


def test_lwe_amplitude_replaces_every_mode_amplitude(dm):
    """``lwe.amplitude_m`` (the scan's axis) sets every mode's RMS / static value; out of range: refused."""
    from ristretto_grid.config import ConfigError, compose

    modes = [LweModeConfig(kind="petal", amplitude_m=1e-7, static=True, quadrants=[0], terms=["piston"]),
             LweModeConfig(kind="cooling", amplitude_m=2e-7, static=True, spiders=[1])]
    lwe = L.LowWindEffect.from_config(LweConfig(enabled=True, modes=modes, amplitude_m=5e-7), dm.pupil, dm,
                                      0.01, 1e-3, np.random.default_rng(0))
    assert np.allclose(lwe.coefficients_m, [5e-7, 5e-7])
    with pytest.raises(ConfigError, match="lwe.amplitude_m"):
        compose(["lwe=petal", "lwe.amplitude_m=2e-6"])
