"""The HODM's fit at the pupil rim (ristretto_grid.optics.dm): the unmodulated pyramid R-WFS
loses lock where the rim is fitted worse than the interior (docs/findings/rwfs-lock.md)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import distance_transform_edt

from ristretto_grid.config import RunConfig
from ristretto_grid.optics.dm import HODM
from ristretto_grid.optics.pupil import make_pupil


def _in_band_opd(pupil, seed: int = 0) -> np.ndarray:
    """An OPD the DM can make: 300 random sinusoids below its cut-off (10 cycles per pupil of
    the 20), amplitudes falling as f^(-11/6) (the Kolmogorov law)."""
    n = pupil.n_px
    x = np.asarray(pupil.grid.x).reshape(n, n)
    y = np.asarray(pupil.grid.y).reshape(n, n)
    rng = np.random.default_rng(seed)
    opd = np.zeros((n, n))
    for _ in range(300):
        f = rng.uniform(0.3, 10.0) / pupil.diameter_m
        a, ph = rng.uniform(0, 2 * np.pi, size=2)
        opd += f ** (-11 / 6) * np.cos(2 * np.pi * f * (x * np.cos(a) + y * np.sin(a)) + ph)
    return opd.ravel()


def _rim_to_interior(dm: HODM, opd: np.ndarray) -> float:
    """RMS fit residual on the rim (illuminated pixels within one pitch of the outer edge, the
    central obstruction or a spider) over the RMS fit residual inside."""
    p = dm.pupil
    on = np.asarray(p.transmission).reshape(p.n_px, p.n_px) > 0.5
    dist = distance_transform_edt(on) * p.pixel_m
    rim, inner = on & (dist < dm.pitch_m), on & (dist >= dm.pitch_m)
    r = (opd - dm.opd_m(dm.fit_commands(opd)).astype(np.float64)).reshape(on.shape)
    r -= r[on].mean()
    return float(np.sqrt(np.mean(r[rim] ** 2)) / np.sqrt(np.mean(r[inner] ** 2)))


@pytest.fixture(scope="module")
def pupil96():
    return make_pupil(96)   # quick fidelity: 96 px, 41 x 41 actuators


def test_actuators_outside_the_edge_fit_the_rim_as_well_as_the_interior(pupil96):
    """With the actuators up to about one pitch outside the pupil (dm.hodm_min_illumination=0.1),
    an in-band OPD is fitted as well on the rim as inside: measured 0.97 (tolerance: <= 1.3).
    With only the actuators of >= 30 % illumination the rim residual is 3.7x the interior's
    (tolerance: > 3.0), and the unmodulated pyramid loses its lock there (docs/findings/rwfs-lock.md)."""
    opd = _in_band_opd(pupil96)
    assert _rim_to_interior(HODM(pupil96, 41, min_illumination=0.1), opd) <= 1.3
    assert _rim_to_interior(HODM(pupil96, 41, min_illumination=0.3), opd) > 3.0


def test_default_selection_is_the_10_percent_one(pupil96):
    """The default keeps the actuators up to about one pitch outside the edge: 1340 of 41 x 41 at
    quick fidelity, against 1284 at 30 % (docs/findings/rwfs-lock.md)."""
    cfg = RunConfig()
    dm = HODM.from_config(cfg.dm, cfg.fidelity, pupil96, cfg.xao.rate_hz)
    assert cfg.dm.hodm_min_illumination == 0.1
    assert dm.n_act == HODM(pupil96, 41, min_illumination=0.1).n_act == 1340
    assert HODM(pupil96, 41, min_illumination=0.3).n_act == 1284
