"""The sensors' photon split and the R-WFS band as configuration, the per-mode IIR law and the
per-mode fusion of the two sensors (config.derive_sensor_keys, servo.py, control/fusion.py)."""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import ConfigError, compose, resolve, run_id, to_plain
from ristretto_grid.wfs.detector import Detector

FLUX_R, FLUX_B = 4.1e5, 1.3e5          # today's detector fluxes [ph/ms] (conf/xao/goal)


def _cfg(*overrides):
    return resolve(compose(list(overrides))).config


def test_default_fluxes_and_band_are_today():
    x = _cfg().xao
    assert (x.flux_split, x.rwfs_band_m) == (None, None)
    assert (x.rwfs.detector.flux_photons_per_ms, x.bwfs.detector.flux_photons_per_ms) == (FLUX_R, FLUX_B)
    assert x.rwfs.wavelength_m == 1600e-9 and tuple(x.rwfs.band_m) == (1500e-9, 1700e-9)
    # the new keys at their default change no run id (a config written before they existed)
    plain = to_plain(compose([]))
    del plain["xao"]["flux_split"], plain["xao"]["rwfs_band_m"]
    assert run_id(plain) == run_id(compose([]))


@pytest.mark.parametrize("f", [0.1, 0.5, 0.9])
def test_flux_split_conserves_photons(f):
    x = _cfg(f"xao.flux_split={f}", "xao.rate_hz=2000").xao
    r, b = x.rwfs.detector.flux_photons_per_ms, x.bwfs.detector.flux_photons_per_ms
    assert r + b == pytest.approx(FLUX_R + FLUX_B, rel=1e-15)
    assert r == pytest.approx(f * (FLUX_R + FLUX_B), rel=1e-15)
    # photons per frame on the two detectors (same duty cycle): the star's, split
    dt = 1 / 2000.0
    n = [Detector.from_config(d, dt, None, enabled=False).n_photons for d in (x.rwfs.detector, x.bwfs.detector)]
    assert sum(n) == pytest.approx((FLUX_R + FLUX_B) * 1e3 * dt * 0.8, rel=1e-14)


def test_todays_split_is_the_default_fraction():
    f0 = FLUX_R / (FLUX_R + FLUX_B)
    x = _cfg(f"xao.flux_split={f0!r}").xao
    assert x.rwfs.detector.flux_photons_per_ms == pytest.approx(FLUX_R, rel=1e-14)
    assert x.bwfs.detector.flux_photons_per_ms == pytest.approx(FLUX_B, rel=1e-14)


def test_rwfs_band_moves_wavelength_band_dar_and_index():
    from ristretto_grid.optics.atmosphere import Atmosphere
    c = _cfg("xao.rwfs_band_m=[1.2e-6,0.3e-6]")
    assert c.xao.rwfs.wavelength_m == 1.2e-6
    assert tuple(c.xao.rwfs.band_m) == pytest.approx((1.05e-6, 1.35e-6), rel=1e-15)
    # another instrument (the R-WFS calibration depends on its wavelength)
    assert resolve(compose(["xao.rwfs_band_m=[1.2e-6,0.3e-6]"])).instrument_id != resolve(compose([])).instrument_id
    # the atmosphere reads the R-WFS row's wavelength as the reference of the DAR and of the air index
    from ristretto_grid.instrument import WavelengthRows
    rows = WavelengthRows.for_wavelengths(c.xao.rwfs.wavelength_m, c.xao.bwfs.wavelength_m, c.piaan.wavelengths_m)
    assert rows.wavelengths_m[rows.rwfs] == 1.2e-6


def test_fourier_model_reads_split_and_band():
    from ristretto_grid.fourier.model import FourierModel
    base = FourierModel(compose(["xao.rate_hz=2000"]))
    m = FourierModel(compose(["xao.rate_hz=2000", "xao.flux_split=0.5", "xao.rwfs_band_m=[1.2e-6,0.2e-6]"]))
    half = 0.5 * (FLUX_R + FLUX_B) * 1e3 * 0.8 / 2000
    assert m.wfs_r.photons_per_frame == pytest.approx(half, rel=1e-14)
    assert m.wfs_b.photons_per_frame == pytest.approx(half, rel=1e-14)
    assert base.wfs_r.photons_per_frame == pytest.approx(FLUX_R * 1e3 * 0.8 / 2000, rel=1e-14)
    assert (base.wfs_r.wavelength_m, m.wfs_r.wavelength_m) == (1600e-9, 1.2e-6)


@pytest.mark.parametrize("override,needle", [("xao.flux_split=1.0", "xao.flux_split"),
                                             ("xao.flux_split=0", "xao.flux_split"),
                                             ("xao.rwfs_band_m=[1.6e-6]", "xao.rwfs_band_m"),
                                             ("xao.rwfs_band_m=[1.6e-6,4e-6]", "xao.rwfs_band_m")])
def test_bad_split_or_band_refused(override, needle):
    with pytest.raises(ConfigError, match=needle.replace(".", r"\.")):
        compose([override])


# --------------------------------------------------------------------------- the IIR law
from ristretto_grid import servo  # noqa: E402
from ristretto_grid.control.controllers import ModalIIR, ModalIntegrator  # noqa: E402
from ristretto_grid.control.laws import make_law  # noqa: E402


@pytest.mark.parametrize("d", [1, 2, 3])
def test_iir_integrator_stability_limit_is_the_closed_form(d):
    g_max = 2 * np.sin(np.pi / (2 * (2 * d - 1)))
    assert servo.iir_is_stable(0.999 * g_max, [1.0], [], d) and not servo.iir_is_stable(1.001 * g_max, [1.0], [], d)
    # same poles as the integrator's z^d - (1 - leak) z^(d-1) + g
    z = np.sort_complex(servo.iir_closed_loop_poles(0.4, [0.99], [], d))
    assert np.allclose(z, np.sort_complex(np.roots(servo._poly(0.4, d, 0.01))), atol=1e-12)
    # double integrator: poles at 1 of multiplicity 2 -> unstable at any gain without a zero
    # (d = 1: z^2 - (2 - g) z + 1, product of the poles 1); a zero at 0.9 stabilises a small gain
    assert not any(servo.iir_is_stable(g, [1.0, 1.0], [], d) for g in (0.01, 0.1, 0.5))
    assert servo.iir_is_stable(0.05, [1.0, 1.0], [0.9], d)


def test_iir_noise_gain_and_rejection_of_the_integrator():
    for d, g in ((1, 0.5), (2, 0.3)):
        law = servo.IIRLaw(2000.0, d, g)
        assert law.noise_gain == pytest.approx(servo.noise_gain(g, d), rel=1e-12)
        f = np.linspace(1, 999, 7)
        assert np.allclose(law.rejection(f), servo.rejection(f, g, d, rate_hz=2000.0), rtol=1e-12)
    assert servo.IIRLaw(2000.0, 1, 0.5, (1.0, 1.0)).noise_gain == float("inf")


def _drive(ctrl, m, b_from=None):
    """Step a controller on measurements ``m`` (T, n); return the applied commands (T, n)."""
    T, n = m.shape
    out = np.empty_like(m)
    rng = np.random.default_rng(5)
    comp = 1.0 + 0.1 * rng.random(n)
    for k in range(T):
        out[k] = ctrl.applied_m()
        scale = np.full(n, min(1.0, 0.3 + k / 20))
        ctrl.step(m[k], scale, b_from is not None and k >= b_from, comp)
        if k == T // 2:
            ctrl.reset()
    return out


@pytest.mark.parametrize("leak", [0.0, 0.02])
def test_iir_integrator_is_bit_identical_to_the_integrator(leak):
    rng = np.random.default_rng(1)
    n, T, d = 50, 300, 2
    m = rng.standard_normal((T, n)) * 1e-8
    gains, gb = np.full(n, 0.4), np.full(10, 0.3)
    ref = _drive(ModalIntegrator(n, d, gains, gb, (5, 15), leak=leak), m, b_from=100)
    iir = _drive(ModalIIR.from_bins(n, d, gains, gb, (5, 15), [0], [[1.0 - leak]], [[]]), m, b_from=100)
    assert np.array_equal(ref, iir)


def test_iir_double_integrator_and_bins_against_a_reference_filter():
    """Two bins (integrator on modes 0-19, C = g (1 - 0.9/z) / (1 - 1/z)^2 on 20-39), open
    loop: the commands are scipy's lfilter of g m through each bin's C, delayed d frames."""
    from scipy.signal import lfilter
    rng = np.random.default_rng(2)
    n, T, d = 40, 200, 1
    m = rng.standard_normal((T, n))
    ctrl = ModalIIR.from_bins(n, d, np.full(n, 0.1), None, None, [0, 20], [[1.0], [1.0, 1.0]], [[], [0.9]])
    out = np.empty_like(m)
    for k in range(T):
        out[k] = ctrl.applied_m()
        ctrl.step(m[k], np.ones(n), False, None)
    ref = np.zeros_like(m)
    ref[d:, :20] = lfilter([0.1], [1.0, -1.0], m[:, :20], axis=0)[:-d]
    ref[d:, 20:] = lfilter([0.1, -0.09], [1.0, -2.0, 1.0], m[:, 20:], axis=0)[:-d]
    assert np.allclose(out, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_iir_law_from_config_and_stability_refusal():
    c = _cfg("xao.controller=iir", "xao.iir_bins=[1,101]", "xao.iir_gain=[1.0,0.5]",
             "xao.iir_poles=[[1.0],[0.98]]", "xao.iir_zeros=[[],[]]")
    law = make_law(c.xao, 1000, (0, 100))
    assert isinstance(law, ModalIIR)
    assert law.gains[0] == 1.0 and law.gains[200] == 0.5 and np.all(law.gains_b == 0.5)
    assert law.alpha[0, 0] == 1.0 and law.alpha[500, 0] == 0.98
    for bad, needle in ((["xao.iir_poles=[[1.0,1.0]]"], "unstable"),              # double integrator, no zero
                        (["xao.gain=2.5"], "unstable"),                             # above g_max = 2 at d = 1
                        (["xao.iir_bins=[1,50]"], "one entry per bin"),
                        (["xao.iir_bins=[1,5000]", "xao.iir_gain=[1.0,1.0]", "xao.iir_poles=[[1.0],[1.0]]",
                          "xao.iir_zeros=[[],[]]"], "within 1..fidelity.n_modes"),
                        (["xao.fusion=mixed"], "xao.fusion"),
                        (["xao.gain_mode=optimized"], "xao.gain_mode")):
        with pytest.raises(ConfigError, match=needle):
            compose(["xao.controller=iir"] + bad)


def test_unstable_iir_is_one_line_and_exit_2_from_the_cli(capsys):
    from ristretto_grid.cli import main
    rc = main(["simulate", "--cfg", "xao.controller=iir", "xao.delay_frames=2", "xao.iir_gain=[1.5]"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "xao.iir_poles" in err and "unstable at loop gain 1.5 with delay 2" in err


# --------------------------------------------------------------------------- fusion
from ristretto_grid.control.fusion import Fusion, fused_variance, index_mask, inverse_variance_weights  # noqa: E402


def test_two_sensor_toy_fusion_never_worse_than_the_better_sensor():
    """Two unbiased sensors of known noise per mode (R better on some modes, B on others, equal
    on some), optical gains compensated: the fused estimate's measured variance is <= the
    better sensor's on every mode (5-sigma sampling margin) and matches v_R v_B / (v_R + v_B)."""
    rng = np.random.default_rng(11)
    n, T = 60, 40000
    sd_r = np.geomspace(0.2, 5.0, n)                        # R-WFS noise rises with the mode ...
    sd_b = np.full(n, 1.0)                                  # ... the B-WFS is flat
    og_r, og_b = np.linspace(0.5, 1.0, n), np.linspace(0.9, 0.6, n)
    truth = rng.standard_normal((T, n)) * 3.0
    m_r = og_r * truth + sd_r * og_r * rng.standard_normal((T, n))   # raw estimates, calibration units
    m_b = og_b * truth + sd_b * og_b * rng.standard_normal((T, n))
    f = Fusion(slice(0, n), (sd_r * og_r) ** 2, (sd_b * og_b) ** 2, np.zeros(n, bool), np.zeros(n, bool))
    out = np.empty(n)
    err = np.empty((T, n))
    for k in range(T):
        f.combine(m_r[k], 1 / og_r, m_b[k], 1 / og_b, out)
        err[k] = out - truth[k]
    v = err.var(axis=0)
    v_best = np.minimum(sd_r, sd_b) ** 2
    theory = (sd_r * sd_b) ** 2 / (sd_r ** 2 + sd_b ** 2)
    assert np.all(v <= v_best * (1 + 5 * np.sqrt(2 / T)))
    assert np.allclose(v, theory, rtol=5 * np.sqrt(2 / T))
    # where the sensors are equal the fusion halves the variance
    eq = np.argmin(np.abs(sd_r - 1.0))
    assert v[eq] == pytest.approx(0.5 * sd_r[eq] ** 2, rel=0.05)


def test_fusion_exclusion_of_a_biased_sensor():
    """A sensor with a known bias in some modes (an index set) is left out there: the fused
    estimate has no bias; elsewhere it is the inverse-variance one. A sensor below its
    optical-gain gate in a mode (out of its linear range) is left out too."""
    n = 8
    var = np.ones(n)
    ex_r = index_mask([3, 4, 99], 0, n)                     # 1-based modes 3, 4 (99: outside, no effect)
    assert ex_r.tolist() == [False, False, True, True, False, False, False, False]
    f = Fusion(slice(0, n), var, var, ex_r, np.zeros(n, bool), gate_r=0.0, gate_b=0.3)
    out = np.empty(n)
    truth = np.arange(n, dtype=float)
    bias = np.where(ex_r, 5.0, 0.0)
    w = f.combine(truth + bias, 1.0, truth, 1.0, out)
    assert np.array_equal(out, truth) and w.tolist() == [0.5, 0.5, 0, 0, 0.5, 0.5, 0.5, 0.5]
    comp_b = np.where(np.arange(n) == 6, 1 / 0.2, 1.0)         # B-WFS optical gain 0.2 < gate 0.3 in mode 7
    assert f.weights(1.0, comp_b)[6] == 1.0 and f.weights(1.0, comp_b)[5] == 0.5
    assert fused_variance(var, var, inverse_variance_weights(var, var)).tolist() == [0.5] * n
    # both excluded: the B-WFS (today's split); a noiseless sensor takes the mode
    assert inverse_variance_weights([1.0], [1.0], [True], [True])[0] == 0.0
    assert inverse_variance_weights([0.0], [1.0])[0] == 1.0


def test_fused_gain_is_the_weight_blend():
    ctrl = ModalIntegrator(6, 1, np.full(6, 1.0), np.full(3, 0.5), (0, 3))
    ctrl.fusion_w_r = np.array([1.0, 0.0, 0.5])
    g = ctrl.effective_gains(np.ones(6), True, None)
    assert g.tolist() == [1.0, 0.5, 0.75, 1.0, 1.0, 1.0]


# --------------------------------------------------------------------------- the full loop
E2E = ["condition=p50", "airmass=1.25", "xao.rate_hz=2000", "piaan.enabled=false", "duration_s=0.07",
       "xao.t_switch_s=0.04", "seed=2"]
TIMING = {"wall_s", "calibration_s", "ms_per_frame"}


@pytest.fixture(scope="module")
def e2e():
    from ristretto_grid.simulate import simulate
    memo = {}

    def run(*ov):
        if ov not in memo:
            memo[ov] = simulate(compose(E2E + list(ov)))
            assert str(memo[ov].status.values) == "ok", str(memo[ov].reason.values)
        return memo[ov]

    return run


def test_iir_integrator_gives_the_integrators_records_e2e(e2e):
    """The integrator-equivalent IIR law (one bin, pole 1, no zero) and today's integrator:
    every record variable bit-identical (the B-WFS hand-over included)."""
    a, b = e2e(), e2e("xao.controller=iir")
    assert a.t_bwfs_switch_s.values == pytest.approx(0.04, abs=0.011)
    for v in a.data_vars:
        if v not in TIMING:
            assert a[v].identical(b[v]), v


def test_weighted_fusion_runs_and_changes_the_b_wfs_modes_e2e(e2e):
    a, w = e2e(), e2e("xao.fusion=weighted")
    assert float(w.wfe_nm) != float(a.wfe_nm) and np.isfinite(float(w.wfe_nm))
    assert w.t_bwfs_switch_s.values == a.t_bwfs_switch_s.values


def test_fourier_iir_integrator_equals_the_integrator_and_bins_act():
    from ristretto_grid.fourier.model import FourierModel
    ov = ["xao.rate_hz=2000", "condition=p50", "airmass=1.25"]
    a = FourierModel(compose(ov)).psd_terms()
    b = FourierModel(compose(ov + ["xao.controller=iir"])).psd_terms()
    for name in a:
        assert np.allclose(a[name], b[name], rtol=1e-10, atol=1e-30 + 1e-10 * np.abs(a[name]).max()), name
    # a leaky law on modes 201- : more servo lag there, none on the first bin's ring
    c = FourierModel(compose(ov + ["xao.controller=iir", "xao.iir_bins=[1,201]", "xao.iir_gain=[1.0,1.0]",
                                   "xao.iir_poles=[[1.0],[0.9]]", "xao.iir_zeros=[[],[]]"])).psd_terms()
    assert c["servo_lag"].sum() > 1.01 * a["servo_lag"].sum()


def test_fourier_weighted_fusion_limits():
    """A noiseless B-WFS takes every fused frequency (weighted = split, every term); a noiseless
    R-WFS takes them all (no noise left on the B-WFS domain, the R-WFS gain there); with both
    noisy the fused noise PSD is at most the better sensor's at the same gain."""
    from ristretto_grid.fourier import control as fcontrol
    from ristretto_grid.fourier.model import FourierModel
    ov = ["xao.rate_hz=2000", "condition=p50", "airmass=1.25"]
    split_b = FourierModel(compose(ov + ["noise.bwfs=false"])).psd_terms()
    fused_b = FourierModel(compose(ov + ["noise.bwfs=false", "xao.fusion=weighted"])).psd_terms()
    for name in split_b:
        assert np.array_equal(split_b[name], fused_b[name]), name
    m = FourierModel(compose(ov + ["noise.rwfs=false", "xao.fusion=weighted"]))
    t = m.psd_terms()
    _, bd, _ = m.domains()
    assert np.all(t["noise"][:, bd] == 0)
    # the weights on both noisy sensors: fused noise factor w_R (R dominant) or 1 - w_R, <= 1
    m = FourierModel(compose(ov + ["xao.fusion=weighted"]))
    groups = [(m.domains()[2], m.wfs_r, m.ctrl_r), (m.domains()[1], m.wfs_b, m.ctrl_b)]
    out, factor = fcontrol.fuse_groups(m, groups, {id(m.wfs_r): True, id(m.wfs_b): True})
    assert np.all(factor[bd] <= 1.0) and np.all(factor[bd] >= 0.5) and np.all(factor[~bd] == 1.0)
    assert len(out) > 2


def test_fusion_telemetry_measures_each_sensors_noise():
    """POL of two sensors = a common red turbulence + white noise of known variance per mode:
    the telemetry's plateau variances within 15 % (window 400 frames, 100 modes pooled per
    check) and the weights they give."""
    from ristretto_grid.control.fusion import FusionTelemetry
    rng = np.random.default_rng(4)
    n, rate = 20, 2000.0
    sd_r, sd_b = np.full(n, 2.0), np.full(n, 1.0)
    tel = FusionTelemetry(n, rate, window_frames=400, update_frames=100)
    turb = np.zeros(n)
    got = None
    for k in range(400):
        turb = 0.99 * turb + 0.1 * rng.standard_normal(n)          # red: little power near Nyquist
        v = tel.push(turb + sd_r * rng.standard_normal(n), turb + sd_b * rng.standard_normal(n))
        assert (v is None) == (k != 399)
        got = v if v is not None else got
    assert np.mean(got[0]) == pytest.approx(4.0, rel=0.15) and np.mean(got[1]) == pytest.approx(1.0, rel=0.15)
    f = Fusion(slice(0, n), np.ones(n), np.ones(n), np.zeros(n, bool), np.zeros(n, bool), measured=got)
    assert np.mean(f.weights(1.0, 1.0)) == pytest.approx(0.2, abs=0.05)       # 1 / (4 + 1)


def test_weighted_fusion_with_optimized_gains_e2e(e2e):
    """Optimized gains: the fusion's variances from the telemetry (windows short enough to
    update after the hand-over); the run completes with the B-WFS on."""
    w = e2e("xao.fusion=weighted", "xao.gain_mode=optimized", "xao.gain_update_s=0.01", "xao.gain_window_s=0.02",
            "xao.control_settle_s=0.002")
    assert np.isfinite(float(w.wfe_nm)) and np.isfinite(float(w.t_bwfs_switch_s))
