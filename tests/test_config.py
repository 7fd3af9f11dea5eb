"""Config tree and schema (SPEC section 10): names, overrides, clear errors."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from omegaconf import OmegaConf

from ristretto_grid.config import (ConfigError, RunConfig, RunSpec, as_structured, compose, duration_s,
                                   instrument_id, resolve, run_id, to_plain, validate)
from ristretto_grid.optics.pupil import make_pupil


@pytest.mark.parametrize("name,seeing,wind", [("p10", 0.52, 5.2), ("p25", 0.62, 6.3), ("p50", 0.76, 9.5),
                                              ("p75", 0.96, 11.7), ("p90", 1.26, 15.0)])
def test_conditions_of_the_spec(name, seeing, wind):
    c = compose([f"condition={name}"])
    assert (c.condition.seeing_arcsec, c.condition.wind_mps) == (seeing, wind)


def test_groups_and_fidelities():
    paper = compose(["fidelity=paper", "xao=baseline", "atmosphere=paranal9"])
    assert (paper.fidelity.pupil_px, paper.fidelity.n_subap, paper.fidelity.hodm_actuators) == (120, 60, 41)
    assert paper.fidelity.n_modes >= 1200 and paper.fidelity.duration_s == 5.0
    assert (paper.xao.rate_hz, paper.xao.delay_frames, paper.xao.gain) == (2000.0, 2, 0.4)
    assert len(paper.atmosphere.heights_m) == 9 and paper.atmosphere.speeds_mps is None
    quick = compose([])
    assert quick.fidelity.name == "quick" and quick.fidelity.pupil_px < 120
    goal = compose(["xao=goal"])
    assert (goal.xao.rate_hz, goal.xao.delay_frames, goal.xao.gain) == (4000.0, 1, 1.0)
    m = compose(["xao=minimum"])
    assert m.xao.rwfs.sides == 4 and m.xao.rwfs.modulation_lod > 0 and m.xao.rate_hz == 1500.0


@pytest.mark.parametrize("override,needle", [
    (["xao.rat_hz=3000"], "rat_hz"),                    # misspelled key
    (["airmass=high"], "airmass"),                      # wrong type
    (["condition=p99"], "condition/p99"),               # unknown option
    (["condition.seeing_arcsec=-0.5"], "condition.seeing_arcsec"),
    (["airmass=0.9"], "airmass"),
    (["xao.rwfs.type=shack"], "xao.rwfs.type"),
    (["fidelity.n_subap=7"], "fidelity.n_subap"),
])
def test_bad_config_fails_naming_the_key(override, needle):
    with pytest.raises(ConfigError) as e:
        compose(override)
    assert needle in str(e.value)


def test_run_identity():
    a = compose(["seed=1"])
    assert run_id(a) == run_id(compose(["seed=1"]))
    assert run_id(a) != run_id(compose(["seed=2"]))
    # execution settings are not physics
    assert run_id(a) == run_id(compose(["seed=1", "store=/tmp/elsewhere.zarr"]))
    # the instrument (calibration) does not depend on the atmosphere, seed or airmass
    assert instrument_id(a) == instrument_id(compose(["seed=3", "condition=p90", "airmass=2.0"]))
    assert instrument_id(a) != instrument_id(compose(["fidelity=paper"]))
    # duration resolved from the fidelity in the identity
    assert run_id(a) == run_id(compose(["seed=1", f"duration_s={to_plain(a)['fidelity']['duration_s']}"]))


def test_vlt_pupil():
    """VLT UT3: D = 8 m, obstruction 1.116 m, 4 spiders of 40 mm (SPEC section 1)."""
    p = make_pupil(120)
    area_m2 = p.transmission.sum() * p.pixel_m ** 2
    disc = np.pi / 4 * (8.0 ** 2 - 1.116 ** 2)
    spiders = 4 * 0.040 * (4.2197 - 0.6)            # approximate spider area inside the pupil
    assert area_m2 == pytest.approx(disc - spiders, rel=5e-3)
    assert p.segments.shape == (4, 120 * 120)
    # the 4 quadrants tile the pupil (spider pixels excepted)
    assert p.segments.sum() == pytest.approx(p.transmission.sum(), rel=2e-2)
    assert np.all(p.segments.sum(axis=0) <= p.transmission + 1e-9)


# ------------------------------------------------------------------ one home for every default
def test_constructor_defaults_are_the_schemas():
    """The schema is the only place defaults live: the physics classes' keyword defaults are
    read from it (a changed schema default changes them too)."""
    from ristretto_grid.config import DetectorConfig, DMConfig
    from ristretto_grid.optics.dm import HODM, LODM
    from ristretto_grid.wfs.detector import Detector

    d, s = Detector(1e5, 1e-3, enabled=False), DetectorConfig()
    assert (d.duty_cycle, d.excess_noise_factor, d.read_noise_e, d.excess_model) == (
        s.duty_cycle, s.excess_noise_factor, s.read_noise_e, s.excess_model) == (0.8, 1.3, 0.3, "scaled_poisson")
    p, dm = make_pupil(32), DMConfig()
    h = HODM(p, n_across=9)
    assert (h.coupling, h.stroke_m, h.min_illumination) == (dm.hodm_coupling, dm.hodm_stroke_m,
                                                           dm.hodm_min_illumination)
    lo = LODM(p)
    assert (lo.coupling, lo.stroke_m, lo.rise_time_s) == (dm.lodm_coupling, dm.lodm_stroke_m, dm.lodm_rise_time_s)


def test_paranal_profile_written_once_in_conf():
    """paranal9 interpolates the winds of the 10-layer profile: its wind_reference is exactly
    the paranal10 layers, both from conf/atmosphere_profile/paranal10.yaml."""
    a10 = compose(["atmosphere=paranal10"]).atmosphere
    a9 = compose(["atmosphere=paranal9"]).atmosphere
    for k in ("heights_m", "fractions", "speeds_mps", "directions_deg"):
        assert list(a9.wind_reference[k]) == list(a10[k])
    with pytest.raises(ConfigError, match="wind_reference"):
        compose(["atmosphere=paranal10", "atmosphere.speeds_mps=null"])


@pytest.mark.parametrize("sensor,kind,key,value", [
    ("rwfs", "zernike", "phase_shift_rad", 1.5707963267948966),   # a pi/2 Zernike R-WFS
    ("bwfs", "pyramid", "sides", 4),                                # a 4-sided pyramid B-WFS
])
def test_every_wfs_type_reads_its_fields_in_both_models(sensor, kind, key, value):
    """Either sensor can be either type: the e2e sensor and the Fourier model read the same
    configured optics (no silent pi/8 / 3 sides in one model and pi/2 / 4 in the other)."""
    from ristretto_grid.config import as_structured
    from ristretto_grid.fourier.model import FourierModel
    from ristretto_grid.wfs.factory import make_wfs

    over = [f"xao.{sensor}.type={kind}", f"xao.{sensor}.{key}={value}"]
    cfg = as_structured(compose(over))
    wc = getattr(cfg.xao, sensor)
    w = make_wfs(wc, make_pupil(32), 16, 3)
    assert getattr(w, key) == pytest.approx(value)
    fm = FourierModel(compose(over + ["piaan.enabled=false"]))
    wm = fm.wfs_r if sensor == "rwfs" else fm.wfs_b
    assert wm.kind == kind
    if key == "sides":
        assert wm.sides == value
    else:                         # the Fourier model's Zernike sensitivity at the configured shift
        from ristretto_grid.fourier.model import _zernike_s2
        assert wm.zernike_sensitivity2 == pytest.approx(_zernike_s2(fm.n_px, value, wc.dot_diameter_lod))


@pytest.mark.parametrize("override,needle", [
    (["xao.optical_gain=convolutional"], "old name of probes"),
    (["xao.bwfs.type=pyramid", "xao.bwfs.sides=5"], "xao.bwfs.sides"),
    (["xao.rwfs.type=zernike", "xao.rwfs.phase_shift_rad=4"], "xao.rwfs.phase_shift_rad"),
    (["xao.leak=1.5"], "xao.leak"),
    (["xao.gain_ramp_start=0"], "xao.gain_ramp_start"),
])
def test_validate_names_the_key(override, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        compose(override)


def test_simulate_returns_exceptions_as_failed_records(monkeypatch):
    """A run's own exception is its record: status failed, the type and message in reason."""
    from ristretto_grid import simulate as S
    from ristretto_grid.instrument import Instrument

    def boom(*a, **k):
        raise RuntimeError("calibration exploded")

    monkeypatch.setattr(Instrument, "build", classmethod(lambda cls, *a, **k: boom()))
    ds = S.simulate(compose(["duration_s=0.01"]))
    assert str(ds.status.values) == "failed"
    assert "RuntimeError: calibration exploded" in str(ds.reason.values)
    assert np.isnan(float(ds.wfe_nm))
    with pytest.raises(ConfigError):              # configuration errors still raise, before any work
        S.simulate({**to_plain(compose([])), "airmass": 0.5})


@pytest.mark.parametrize("over", [[], ["lwe=petal", "seed=3"], ["fidelity.science_sample_s=0.001", "duration_s=0.2"]])
def test_resolve_normalises_once_with_the_same_ids_for_every_form(over):
    c = compose(over)
    spec = resolve(c)
    assert isinstance(spec, RunSpec) and isinstance(spec.config, RunConfig)
    assert resolve(spec) is spec and as_structured(spec) is spec.config     # idempotent
    forms = (c, to_plain(c), as_structured(c), spec.config, spec)
    assert {run_id(f) for f in forms} == {spec.run_id}
    assert {instrument_id(f) for f in forms} == {spec.instrument_id}
    assert {duration_s(f) for f in forms} == {spec.duration_s}
    assert to_plain(spec) == to_plain(c) == to_plain(spec.config)
    assert resolve(to_plain(c)).run_id == resolve(as_structured(c)).run_id == spec.run_id


def test_resolved_config_is_read_only():
    spec = resolve(compose([]))
    with pytest.raises(AttributeError, match="read-only"):
        spec.config.xao.gain = 0.5
    with pytest.raises(AttributeError, match="read-only"):
        spec.config.xao.rwfs.detector.read_noise_e = 0.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.run_id = "x"
    assert isinstance(spec.config.piaan.wavelengths_m, tuple)      # lists frozen too
    variant = dataclasses.replace(spec.config.xao, gain=0.5)        # a variant is a new, mutable object
    variant.leak = 0.01
    assert spec.config.xao.gain == 1.0
    assert OmegaConf.to_container(OmegaConf.structured(spec.config))["xao"]["gain"] == 1.0
    loose = as_structured(compose([]))                               # not resolved: still mutable
    loose.xao.gain = 0.5
    assert resolve(loose).config.xao.gain == 0.5


def test_validate_reports_every_block_in_order():
    c = {**to_plain(compose([])), "airmass": 0.5, "seed": -1, "model": "tiptop"}
    c["fidelity"]["n_modes"] = 1
    c["xao"]["leak"] = 1.5
    c["piaan"]["decimation"] = 0
    with pytest.raises(ConfigError) as e:
        validate(c)
    keys = [part.split("=")[0] for part in str(e.value).removeprefix("bad configuration: ").split("; ")]
    assert keys == ["airmass", "fidelity.n_modes", "xao.leak", "xao.bwfs.last_mode", "piaan.decimation",
                    "model", "seed"]
    with pytest.raises(ConfigError, match="airmass"):
        resolve(c)


def test_partial_plain_config_is_checked_with_the_schema_defaults():
    """An older store's config without a later key or block validates (schema defaults) and keeps its id."""
    full = to_plain(compose([]))
    old = to_plain(compose([]))
    del old["fidelity"]["science_sample_s"], old["lwe"], old["vibration"]
    validate(old)
    assert run_id(old) == run_id(full) and resolve(old).run_id == run_id(full)
    assert resolve(old).config.fidelity.science_sample_s == 0.0
