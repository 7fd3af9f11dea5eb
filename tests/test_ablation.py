"""The error-budget switches of the end-to-end model, each against what it
must remove, with numbers from the model's own definitions (fidelity=quick)."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import ConfigError, as_structured, compose
from ristretto_grid.control.loop import Detectors, Loop
from ristretto_grid.instrument import Instrument
from ristretto_grid.optics.atmosphere import Atmosphere
from ristretto_grid.optics.refraction import Site


def test_per_sensor_noise_switches():
    inst = Instrument.build(compose([]))
    for over, r, b in ((["noise.rwfs=false"], False, True), (["noise.bwfs=false"], True, False),
                       (["noise.enabled=false"], False, False), ([], True, True)):
        d = Detectors.from_config(as_structured(compose(over)), inst, 1 / 4000)
        assert (d.rwfs.enabled, d.bootstrap.enabled, d.bwfs.enabled) == (r, r, b), over


def test_index_chromatism_scales_each_row_by_the_refractivity():
    from ristretto_grid.optics.pupil import make_pupil

    pup, wl = make_pupil(16), [1600e-9, 925e-9, 620e-9, 840e-9]
    on = Atmosphere.for_run(compose(["seed=4"]), pup, wl, duration_s=0.01)
    off = Atmosphere.for_run(compose(["seed=4", "atmosphere.index_chromatism=false"]), pup, wl, duration_s=0.01)
    a, b = on.opd_m(0.005), off.opd_m(0.005)
    site = Site(pressure_pa=744e2, temperature_k=283.15, relative_humidity=0.15, co2_ppm=450.0)
    ratio = np.array([(site.index(w) - 1) / (site.index(1600e-9) - 1) for w in wl])
    np.testing.assert_allclose(a, b * ratio[:, None], rtol=1e-6, atol=1e-6 * np.abs(b).max())
    # the science band sees ~1.2 % more OPD than the R-WFS (the Fourier model's chromatism term)
    assert ratio[0] == 1.0 and ratio[2] - 1 == pytest.approx(0.0127, abs=0.001)


def test_ideal_lag_free_loop_leaves_exactly_the_projection_residual():
    """Ideal sensor, no noise, lag-free, gain 1, HODM only: the command of a frame is the modal
    projection of that frame's turbulence (a_k = a_(k-1) + P(t_k - DM a_(k-1)) = P t_k), so the
    residual is the turbulence outside the controlled modes: (I - Pi) t at every wavelength row."""
    dur = 0.05        # 10 ms bootstrap + the 40-frame ramp after the hand-over end at frame 80 of 200
    cfg = compose(["ablation.ideal_sensor=true", "ablation.lag_free=true", "noise.enabled=false",
                   "xao.bwfs.enabled=false", "dm.lodm_enabled=false", "xao.bootstrap_s=0.01",
                   f"duration_s={dur}", "piaan.enabled=false", "condition=p10"])
    c = as_structured(cfg)
    inst = Instrument.build(cfg)
    loop = Loop.from_config(inst, c, dur)
    loop.run()
    turb = loop.atm.opd_m((loop.n_frames - 1) * loop.dt).astype(np.float64)
    w = inst.pupil_weights
    modes = inst.modes.astype(np.float64)
    for row in (inst.rows.rwfs, inst.rows.science.start):
        t = turb[inst.rows.rwfs]                          # the sensor's row drives the command
        expect = turb[row] - modes.T @ (modes @ (w * t))
        got = loop.last_residual_m[row].astype(np.float64)
        rms = lambda x: np.sqrt(w @ x ** 2 - (w @ x) ** 2)   # noqa: E731
        assert rms(got) == pytest.approx(rms(expect), rel=2e-3), (row, rms(got), rms(expect))
    assert rms(turb[inst.rows.rwfs]) > 10 * rms(loop.last_residual_m[inst.rows.rwfs].astype(np.float64))


def test_ideal_sensor_noise_is_the_calibrated_noise():
    """The ideal sensor's noise has the per-mode variance of the real sensor's estimate on a
    flat wavefront (Monte Carlo over 64 reads: 9 % statistical error per mode)."""
    from ristretto_grid.control.ideal_sensor import calibrated_noise_rms_m

    cfg = as_structured(compose(["xao=baseline"]))
    inst = Instrument.build(cfg)
    det = Detectors.from_config(cfg, inst, 1 / 2000)
    s1 = calibrated_noise_rms_m(inst.rwfs, det.rwfs, np.random.default_rng(1))
    s2 = calibrated_noise_rms_m(inst.rwfs, det.rwfs, np.random.default_rng(2))
    assert s1.shape == (inst.n_modes,) and np.all(s1 > 0)
    # two independent calibrations agree within their statistical error, averaged over 100 modes
    assert np.mean(s1[:100] / s2[:100]) == pytest.approx(1.0, abs=0.05)
    # photon noise: 4x the flux -> half the RMS (1/N_photons on the measurement variance, SPEC 9)
    cfg4 = as_structured(compose(["xao=baseline", "xao.rwfs.detector.flux_photons_per_ms=1.64e6",
                                  "xao.rwfs.detector.read_noise_e=0"]))
    cfg1 = as_structured(compose(["xao=baseline", "xao.rwfs.detector.read_noise_e=0"]))
    a = calibrated_noise_rms_m(inst.rwfs, Detectors.from_config(cfg1, inst, 1 / 2000).rwfs, np.random.default_rng(3))
    b = calibrated_noise_rms_m(inst.rwfs, Detectors.from_config(cfg4, inst, 1 / 2000).rwfs, np.random.default_rng(3))
    assert np.median(a / b) == pytest.approx(2.0, rel=0.05)


def test_ideal_sensor_noise_needs_the_ideal_sensor():
    with pytest.raises(ConfigError, match="ablation.ideal_sensor_noise"):
        compose(["ablation.ideal_sensor_noise=true"])


def test_budget_variants_match_the_grid_file():
    """conf/grid/budget.yaml and analysis/budget.py VARIANTS list the same ablation set."""
    import yaml

    from ristretto_grid.analysis.budget import KEYS, VARIANTS
    from ristretto_grid.config import conf_dir

    g = yaml.safe_load((conf_dir() / "grid" / "budget.yaml").read_text())
    ax = g["axes"][0]
    cols = [dict(zip(KEYS, vals)) for vals in zip(*(ax[k] for k in KEYS))]
    assert cols == list(VARIANTS.values())
