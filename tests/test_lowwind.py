"""The low-wind condition (conf/condition/lowwind.yaml, ``condition.ground_wind_mps``)."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import ConfigError, as_structured, compose, resolve
from ristretto_grid.optics.atmosphere import condition_profile


def test_lowwind_sets_the_ground_layer_only():
    low = as_structured(compose(["condition=lowwind"]))
    p25 = as_structured(compose(["condition=p25"]))
    a, b = condition_profile(low.atmosphere, low.condition), condition_profile(p25.atmosphere, p25.condition)
    i = int(np.argmin(a.heights_m))
    assert a.heights_m[i] == pytest.approx(30.0) and a.speeds_mps[i] == pytest.approx(2.0)
    assert b.speeds_mps[i] > 3.0                                   # p25's ground layer is not calm
    rest = np.arange(a.n_layers) != i
    assert np.array_equal(a.speeds_mps[rest], b.speeds_mps[rest])
    assert low.condition.seeing_arcsec == p25.condition.seeing_arcsec


def test_ground_wind_unset_changes_no_identity_and_a_negative_one_is_refused():
    assert resolve(compose([])).run_id == resolve(compose(["condition.ground_wind_mps=null"])).run_id
    with pytest.raises(ConfigError, match="ground_wind_mps"):
        compose(["condition.ground_wind_mps=-1"])
