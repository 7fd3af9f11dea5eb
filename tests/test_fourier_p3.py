"""Term-by-term agreement of the Fourier model with TIPTOP's P3 ``fourierModel``.

P3 is the optional extra ``fourier-check`` (PyPI ``astro-p3``, module ``p3``); without it these
tests are skipped. Both models get the same single-conjugate system: an 8 m pupil with the VLT
central obstruction, the 10-layer Paranal profile scaled to the condition, one pyramid WFS
(no B-WFS: P3 has a single WFS), a square DM correction domain (``fidelity.n_modes`` large),
the same photons per subaperture and frame, loop rate, delay and gain. Fitting, servo-lag and
noise must agree within 20 % (the issue's tolerance). Known differences: P3's fitting stops at
the edge of its PSF field (ours adds the power beyond the grid, +5 %); P3's aliasing uses the
Shack-Hartmann gradient form for the pyramid too, ours the pyramid's own filter (5-10 x lower),
so aliasing is not compared.
"""
from __future__ import annotations

import warnings

import numpy as np
import pytest

fourierModel = pytest.importorskip("p3.aoSystem.fourierModel").fourierModel

from ristretto_grid.config import compose, to_plain  # noqa: E402
from ristretto_grid.fourier.model import FourierModel  # noqa: E402
from ristretto_grid.optics.pupil import VLT_OBSTRUCTION_M  # noqa: E402

SCI_WL = 730e-9

CASES = {
    # RISTRETTO goal: unmodulated pyramid at 1600 nm, 60x60, 41x41 DM, 4 kHz, 1 frame, gain 1
    "ristretto": (["fidelity=paper", "xao=goal", "xao.bwfs.enabled=false", "fidelity.n_modes=1700"], 0.0),
    # SPHERE-like: 40x40 subapertures, 41x41 DM, 1.38 kHz, 2 frames, gain 0.4, modulated (3 lambda/D)
    # 4-sided pyramid at 700 nm, p75 seeing
    "sphere": (["fidelity=paper", "xao=minimum", "xao.bwfs.enabled=false", "fidelity.n_modes=1700",
                "fidelity.n_subap=40", "xao.rate_hz=1380", "xao.rwfs.wavelength_m=700e-9",
                "xao.rwfs.modulation_lod=3", "xao.rwfs.sides=4", "xao.rwfs.detector.flux_photons_per_ms=1e5",
                "condition=p75"], 3.0),
}


def _p3_config(model: FourierModel, modulation: float) -> dict:
    c = model.c
    lay = model.layers
    w = model.wfs_r
    x = c.xao
    n_act = int(c.fidelity.hodm_actuators)
    mas = SCI_WL / (2 * 8.0) / 4.84813681109536e-9          # Nyquist at 730 nm [mas]
    return {
        "telescope": {"TelescopeDiameter": 8.0, "ObscurationRatio": VLT_OBSTRUCTION_M / 8.0,
                      "Resolution": 240, "ZenithAngle": 0.0},
        "atmosphere": {"Wavelength": 500e-9, "L0": lay.outer_scale_m, "Seeing": c.condition.seeing_arcsec,
                       "Cn2Weights": [float(v) for v in lay.weights], "Cn2Heights": [float(v) for v in lay.heights_m],
                       "WindSpeed": [float(v) for v in lay.speeds_mps],
                       "WindDirection": [float(v) for v in np.degrees(np.arctan2(lay.vy_mps, lay.vx_mps))]},
        "sources_science": {"Wavelength": [SCI_WL], "Zenith": [0.0], "Azimuth": [0.0]},
        "sources_HO": {"Wavelength": w.wavelength_m, "Height": 0.0, "Zenith": [0.0], "Azimuth": [0.0]},
        "sensor_science": {"PixelScale": mas, "FieldOfView": 512},
        "sensor_HO": {"WfsType": "Pyramid", "NumberLenslets": [w.n_subap], "PixelScale": 1000,
                      "FieldOfView": 2 * w.n_subap, "Modulation": modulation,
                      "NumberPhotons": [w.photons_per_subap], "SigmaRON": w.read_noise_e,
                      "ExcessNoiseFactor": w.excess_noise_factor},
        "DM": {"NumberActuators": [n_act], "DmPitchs": [8.0 / (n_act - 1)], "DmHeights": [0.0], "AoArea": "square"},
        "RTC": {"LoopGain_HO": x.gain, "SensorFrameRate_HO": x.rate_hz, "LoopDelaySteps_HO": x.delay_frames},
    }


@pytest.mark.parametrize("case", sorted(CASES))
def test_terms_agree_with_p3(case, monkeypatch, tmp_path):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path))
    overrides, modulation = CASES[case]
    cfg = to_plain(compose(overrides + ["piaan.enabled=false"]))
    model = FourierModel(cfg)
    res = model.evaluate()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p3 = fourierModel(None, calcPSF=False, display=False, verbose=False, getErrorBreakDown=True,
                          config_dict=_p3_config(model, modulation))
    theirs = {"fitting": float(p3.wfeFit), "servo_lag": float(p3.wfeS),
              "noise": float(np.atleast_1d(p3.wfeN)[0])}
    i = int(np.argmin(np.abs(res.wavelengths_m - SCI_WL)))
    for term, value in theirs.items():
        ours = float(res.wfe_terms_nm[term][i])
        assert ours == pytest.approx(value, rel=0.20), (case, term, ours, value)


def test_dar_alone_agrees_with_p3(monkeypatch, tmp_path):
    """DAR error of a perfect temporal response against P3's ``differentialRefractionPSD``.

    The issue's case: 40x40 unmodulated pyramid at 925 nm, 2 kHz, 2 frames, gain 0.5, airmass
    1.27, science at 730 nm. P3 evaluates the refractive index at its default conditions (sea
    level, 15 C, 1013.25 hPa, 20 % RH: ``get_refractive_index`` is called without the site) and
    uses the layer height itself (not density weighted): with the same conditions here the two
    must agree within 10 % in WFE (measured: 6.83 nm both). At Paranal's 744 hPa / 10 C the
    dispersion n(925) - n(730) is 0.747 x the sea-level one, and so is our DAR term (5.1 nm);
    with the density-weighted heights (the default) 3.0 nm. The old ``dar`` term (servo+DAR minus
    servo, clipped at 0) was 0 here: the lag x DAR cross-term is -6 to -8 nm.
    """
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path))
    base = ["fidelity=paper", "xao=baseline", "xao.bwfs.enabled=false", "fidelity.n_subap=40",
            "xao.rwfs.wavelength_m=925e-9", "xao.gain=0.5", "airmass=1.27", "piaan.enabled=false",
            # a disc holding the whole 40x40 DM square (P3's "square" AO area), corners included
            "fidelity.n_modes=2600", "atmosphere.density_weighted_height=false"]
    p3_site = ["atmosphere.pressure_hpa=1013.25", "atmosphere.temperature_c=15", "atmosphere.relative_humidity=0.2"]
    model = FourierModel(to_plain(compose(base + p3_site)))
    res = model.evaluate()
    cfg = _p3_config(model, 0.0)
    cfg["telescope"]["ZenithAngle"] = float(np.degrees(np.arccos(1.0 / 1.27)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p3 = fourierModel(None, calcPSF=False, display=False, verbose=False, getErrorBreakDown=True,
                          config_dict=cfg)
    i = int(np.argmin(np.abs(res.wavelengths_m - SCI_WL)))
    theirs = float(np.atleast_1d(p3.wfeDiffRef)[0])
    ours = float(res.wfe_terms_nm["dar"][i])
    assert ours == pytest.approx(theirs, rel=0.10), (ours, theirs)
    # servo+DAR = servo + dar + cross-term, and the cross-term is negative here (it hid the DAR)
    assert float(res.wfe_terms_nm["servo_dar"][i]) < 0
    # at the site conditions the DAR scales as the dispersion, n - 1 ~ P / T
    site = FourierModel(to_plain(compose(base))).evaluate()
    ratio = float(site.wfe_terms_nm["dar"][i]) / ours
    assert ratio == pytest.approx((744.0 / 1013.25) * (288.15 / 283.15), rel=0.02), ratio
