"""The end-to-end residual PSD against the Fourier model at an ideal-sensor, noise-free point.

The point: p50, airmass 1, the default loop (4 kHz, delay 1, gain 1.0), the R-WFS alone (``ablation.ideal_sensor``:
the modal projection of the residual on the 1000 KL modes, no noise), 0.5 s, the 1600 nm row.
Like with like (ristretto_grid/fourier/estimate.py, docs/findings/psf-psd.md): the Fourier
servo-lag law on the run's own turbulence (a 0.5 s run holds too little of it at 1-4 cycles per
pupil for its ensemble mean: 0.69-1.0 of it over seeds) plus the modal fitting of the 1000
modes (the residual of an ideal lag-free loop), both through the record's estimator; the
Fourier model's sharp-domain fitting term (no power inside the control radius) is what misses
the end-to-end residual at 8-20 cycles per pupil.

Run time (2-core machine, loaded): ~40-90 s, one loop run (more when the calibration is cold).
"""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import compose, resolve
from ristretto_grid.control.loop import FOCAL_SAMPLE_S, science_stride
from ristretto_grid.fourier import estimate
from ristretto_grid.fourier.model import FourierModel
from ristretto_grid.instrument import Instrument
from ristretto_grid.optics.atmosphere import Atmosphere
from ristretto_grid.optics.pupil import make_pupil
from ristretto_grid.optics.spatial_psd import SpatialPsd, azimuthal_average
from ristretto_grid.simulate import simulate

POINT = ("fidelity=quick", "ablation.ideal_sensor=true", "noise.enabled=false", "xao.bwfs.enabled=false",
         "dm.lodm_enabled=false", "piaan.enabled=false", "duration_s=0.5", "seed=1")
OCTAVES = ((1, 2), (2, 4), (4, 8), (8, 16), (16, 20.01))      # the controlled band [cycles per pupil]
FITTING = (20.5, 40)


def _band(k, a, b, band):
    s = (k >= band[0]) & (k < band[1])
    return float(np.mean(a[s] / b[s]))


@pytest.fixture(scope="module")
def point():
    spec = resolve(compose(list(POINT)))
    cfg = spec.config
    rec = simulate(spec)
    assert str(rec.status.values) == "ok"
    inst = Instrument.build(spec)
    est = SpatialPsd(inst.pupil)
    kc = est.k_cycles_per_pupil()
    model = FourierModel(cfg)
    row = inst.rows.rwfs
    assert np.isclose(float(rec.psd_wavelength.values[0]), inst.rows.wavelengths_m[row])
    # the run's own turbulence (the loop's atmosphere: same blocks, seed and rows), every frame
    rate = float(cfg.xao.rate_hz)
    n_frames = int(round(spec.duration_s * rate))
    atm = Atmosphere.from_config(cfg.atmosphere, cfg.condition, inst.pupil, inst.wavelengths_m, spec.duration_s,
                                 airmass=cfg.airmass, seed=cfg.seed, reference_wavelength_m=cfg.xao.rwfs.wavelength_m)
    opd = np.stack([atm.opd_m(i / rate, n_rows=row + 1)[row] for i in range(n_frames)])
    every = science_stride(FOCAL_SAMPLE_S, rate, 0)                # the record's PSD frames (no LODM)
    start = int(np.ceil(float(rec.t_converged_s) * rate))
    frames = [i for i in range(start, n_frames) if i % every == 0]
    servo = estimate.servo_lag_on_realization(est, opd, rate, model.ctrl_r, frames)
    modal = estimate.modal_fitting_estimate(inst.modes, inst.pupil_weights, est, model.layers.r0_500_m,
                                            model.layers.outer_scale_m, 10, np.random.default_rng(0))
    k = azimuthal_average(servo, kc)[0]
    prof = lambda a: azimuthal_average(a, kc)[1]                  # noqa: E731
    return {"k": k, "e2e": rec.residual_psd.values[0], "servo": prof(servo), "modal": prof(modal["residual"]),
            "fourier_total": rec.fourier_psd.sel(psd_term="total").values[0],
            "fourier_servo": rec.fourier_psd.sel(psd_term="servo_lag").values[0]}


def test_e2e_psd_is_the_fourier_servo_lag_plus_the_modal_fitting_in_every_octave(point):
    # within +-30 % in each octave of 1-20 cycles per pupil and in the fitting region
    # (measured seed 1: 0.92, 1.06, 1.02, 1.04, 0.97, 1.05; seeds 1-8 all within 0.92-1.11:
    # docs/findings/psf-psd.md)
    p = point
    pred = p["servo"] + p["modal"]
    for band in OCTAVES + (FITTING,):
        assert _band(p["k"], p["e2e"], pred, band) == pytest.approx(1.0, abs=0.30), band


def test_the_sharp_domain_fitting_term_misses_the_modal_fitting_near_the_control_radius(point):
    # the Fourier total (servo lag + a fitting term that is zero inside the control radius) is
    # > 3x below the end-to-end residual at 8-16 and > 30x at 16-20 cycles per pupil (measured
    # 7.5x and 160x), and the modal fitting alone is > 0.5 of the e2e residual there (it is
    # what the sharp domain leaves out): the cause, not a tolerance
    p = point
    assert _band(p["k"], p["e2e"], p["fourier_total"], (8, 16)) > 3.0
    assert _band(p["k"], p["e2e"], p["fourier_total"], (16, 20.01)) > 30.0
    for band in ((8, 16), (16, 20.01)):
        assert _band(p["k"], p["modal"], p["e2e"], band) > 0.5, band


def test_servo_lag_on_the_realization_is_the_fourier_servo_lag_term_at_4_to_8_cycles(point):
    # the time-domain law on the run's turbulence against the model's ensemble term: within 15 %
    # at 4-8 cycles per pupil, where a 0.5 s run holds many independent samples and the term
    # dominates what the filter sees (measured 1.0; at 8-16 it is 1.17, the screens' sub-pixel
    # turbulence aliased onto the pupil pixels: docs/findings/psf-psd.md)
    p = point
    assert _band(p["k"], p["servo"], p["fourier_servo"], (4, 8)) == pytest.approx(1.0, abs=0.15)


def test_expected_estimate_of_the_servo_lag_term_is_the_term_from_2_to_16_cycles():
    # the estimator's window on the closed-loop servo-lag spectrum: its exact expected estimate
    # within 5 % of the term from 2 to 16 cycles per pupil (measured 1.000, 1.001, 0.999)
    cfg = resolve(compose(list(POINT))).config
    model = FourierModel(cfg)
    est = SpatialPsd(make_pupil(model.n_px))
    kc = est.k_cycles_per_pupil()
    ex = estimate.expected_term_estimates(cfg, est, [float(cfg.xao.rwfs.wavelength_m)], ("servo_lag",))["servo_lag"][0]
    k, e = azimuthal_average(ex, kc)
    _, t = azimuthal_average(model.psd_terms()["servo_lag"][0], model.grid.k * model.diameter_m)
    for band in ((2, 4), (4, 8), (8, 16)):
        assert _band(k, e, t, band) == pytest.approx(1.0, abs=0.05), band
