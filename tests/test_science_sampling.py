"""Science outputs sampled every ``fidelity.science_sample_s``: the atmosphere's
science rows only in the frames that read them, the loop itself unchanged frame by frame."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import ConfigError, as_structured, compose, instrument_id, run_id, validate
from ristretto_grid.control.loop import Loop
from ristretto_grid.instrument import Instrument
from ristretto_grid.optics.atmosphere import Atmosphere

BASE = ["condition=p50", "duration_s=0.05", "xao.t_switch_s=0.025"]


def _run(extra):
    cfg = compose(BASE + list(extra))
    inst = Instrument.build(cfg)
    return Loop.from_config(inst, as_structured(cfg), 0.05).run()


def test_atmosphere_first_rows_are_those_of_the_full_call():
    cfg = as_structured(compose(["condition=p50"]))
    inst = Instrument.build(cfg)
    atm = Atmosphere.for_run(cfg, inst.pupil, inst.wavelengths_m, 0.01)
    full = atm.opd_m(0.004)
    out = np.full_like(full, 7.0)
    atm.opd_m(0.004, out=out, n_rows=2)
    np.testing.assert_array_equal(out[:2], full[:2])       # the same numbers
    assert np.all(out[2:] == 7.0)                           # the other rows untouched
    with pytest.raises(ValueError, match="n_rows"):
        atm.opd_m(0.004, out=out, n_rows=0)


def test_science_stride_is_coprime_with_the_offload_period():
    from ristretto_grid.control.loop import LoopSettings, science_stride

    assert science_stride(0.0, 4000.0, 8) == 1
    assert science_stride(1e-3, 4000.0, 8) == 3        # 4 shares a factor with the 8-frame cycle
    assert science_stride(1e-3, 2000.0, 4) == 1        # 2 and 4: every frame
    assert science_stride(1.5e-3, 2000.0, 4) == 3
    assert science_stride(1e-3, 4000.0, 0) == 4        # no LODM: no cycle
    assert science_stride(2e-3, 4000.0, 8) == 7
    cfg = as_structured(compose(["fidelity=paper"]))
    inst = Instrument.build(compose([]))                # the quick instrument has the LODM too
    st = LoopSettings.from_config(cfg, inst)
    assert st.offload_every == 8 and st.science_every == 3


def test_sampled_science_leaves_the_loop_identical_and_samples_the_couplings():
    """One frame in 3 (science_sample_s = 1 ms at 4 kHz, coprime with the 8-frame offload
    cycle) against every frame: the same loop (WFE, its time series, the per-mode residuals, the
    gains: the science rows feed nothing back), and couplings equal, to rounding, to those of
    the same frames taken from a run that computes every frame's science rows
    (``piaan.decimation=3``)."""
    every = _run([])
    sampled = _run(["fidelity.science_sample_s=1e-3"])
    ref_dec = _run(["piaan.decimation=3"])
    for key in ("wfe_nm", "wfe_low_order_nm", "wfe_open_loop_nm"):
        assert sampled[key] == every[key], key
    for key in ("wfe_nm_t", "mode_residual_var", "gain_rwfs"):
        np.testing.assert_array_equal(sampled[key], every[key], err_msg=key)
    np.testing.assert_allclose(sampled["rho_star"], ref_dec["rho_star"], rtol=1e-6)
    np.testing.assert_allclose(sampled["rho_planet"][1:], ref_dec["rho_planet"][1:], rtol=1e-6)
    np.testing.assert_allclose(sampled["psf_730"], every["psf_730"], rtol=1e-6)   # PSF: every 2.5 ms in both
    # the Strehl of one frame in three: the same average to a few per cent over 0.025 s
    np.testing.assert_allclose(sampled["strehl"], every["strehl"], rtol=0.03)
    assert not np.array_equal(sampled["strehl"], every["strehl"])


def test_science_sample_s_identity_and_validation():
    q = compose([])
    assert as_structured(q).fidelity.science_sample_s == 0.0
    # at its default it is not hashed: quick run ids (and the nightly baseline's) are unchanged
    assert run_id(compose(["fidelity.science_sample_s=0"])) == run_id(q)
    assert run_id(compose(["fidelity.science_sample_s=1e-3"])) != run_id(q)
    # a loop setting, not the instrument's: the calibration and the instrument memo are shared
    assert instrument_id(compose(["fidelity.science_sample_s=1e-3"])) == instrument_id(q)
    assert as_structured(compose(["fidelity=paper"])).fidelity.science_sample_s == pytest.approx(1e-3)
    with pytest.raises(ConfigError, match="science_sample_s"):
        validate(compose(["fidelity.science_sample_s=-1"]))
