"""Tests of the Fourier (PSD) model against theory (SPEC section 9) and the record schema."""
from __future__ import annotations

import json
import math
import types

import numpy as np
import pytest
import yaml
from scipy import integrate
from scipy.special import j0

from ristretto_grid import record
from ristretto_grid.config import compose, to_plain
from ristretto_grid.fourier import coupling as fc
from ristretto_grid.fourier import inputs, psd, terms
from ristretto_grid.fourier.commands import fourier_main
from ristretto_grid.fourier.compare import compare_with_fourier
from ristretto_grid.fourier.model import TERMS, FourierModel, simulate_fourier
from ristretto_grid.optics.pupil import make_circular_pupil, make_pupil
from ristretto_grid.piaan import PiaanIFU
from ristretto_grid.servo import Integrator
from ristretto_grid.wfs.pyramid import PyramidWFS
from ristretto_grid.wfs.zernike import ZernikeWFS


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("RISTRETTO_CACHE", str(tmp_path / "cache"))


def _cfg(*overrides):
    return to_plain(compose(list(overrides)))


# --------------------------------------------------------------------------- spectrum
def _radial_structure_function(r, r0, l0, lam):
    """D(r) = 2 int W(k) (1 - J0(2 pi k r)) 2 pi k dk [rad^2] (Hankel form, log-k quadrature)."""
    k = np.logspace(-7, 4, 40001)
    w = psd.von_karman_opd(k, r0, l0) * (2 * np.pi / lam) ** 2
    f = 2 * w * (1 - j0(2 * np.pi * k * r)) * 2 * np.pi * k * k
    return float(integrate.simpson(f, x=np.log(k)))


def test_structure_function_kolmogorov():
    # SPEC 9: D(r) = 6.88 (r/r0)^(5/3); von Karman with L0 = 1e7 m is Kolmogorov to 1 % at r < 2 m
    # (correction ~ 1.5 (r/L0)^(1/3)).
    for r in (0.1, 0.5, 2.0):
        assert _radial_structure_function(r, 0.2, 1e7, 500e-9) == pytest.approx(6.88 * (r / 0.2) ** (5 / 3), rel=0.01)


def test_structure_function_fft_matches_hankel():
    # The FFT structure function of the grid equals the Hankel integral of the same von Karman
    # spectrum (L0 = 20 m, SPEC 1) within 3 % (grid 64 m wide, 1024 points: the low-k Riemann sum
    # and the power beyond the grid, added as 2 sigma^2).
    g = psd.FrequencyGrid(n=1024, dk=1 / 64.0)
    r0, l0, lam = 0.2, 20.0, 500e-9
    w = psd.von_karman_opd(g.k, r0, l0)
    tail = psd.tail_variance_opd(g.k_max, r0, l0) * (2 * np.pi / lam) ** 2
    d = psd.structure_function(w, g, lam, extra_variance_rad2=tail)
    c = g.n // 2
    for j in (2, 8, 32, 128):
        r = j * g.separation_step_m
        assert d[c, c + j] == pytest.approx(_radial_structure_function(r, r0, l0, lam), rel=0.03)
        assert d[c + j, c] == pytest.approx(d[c, c + j])


def test_total_variance_von_karman():
    # Piston-removed Kolmogorov variance over a disc: 1.03 (D/r0)^(5/3) rad^2 (Noll 1976); with
    # L0 = 1e9 m the von Karman value tends to it (rel 1 %; the L0 correction ~ (D/L0)^(1/3)).
    v = psd.total_variance_opd(0.2, 1e9, 8.0) * (2 * np.pi / 500e-9) ** 2
    assert v == pytest.approx(1.03 * (8.0 / 0.2) ** (5 / 3), rel=0.01)


# --------------------------------------------------------------------------- fitting
@pytest.mark.parametrize("n_act,n_modes", [(41, 10 ** 6), (41, 1257), (25, 453)])
def test_fitting_coefficient(n_act, n_modes):
    # SPEC 9: DM fitting error a (d/r0)^(5/3), a in 0.23-0.28 with a perfect sensor (Kolmogorov).
    # Square domain: a = 0.023 * 8 * (3/5) * 2^(5/3) * int_0^(pi/4) cos(t)^(5/3) dt = 0.232;
    # inscribed disc (pi (n_act - 1)^2 / 4 modes) 0.275 (Rigaut 1998). The power beyond the grid is
    # added analytically.
    D, r0, lam = 8.0, 0.15, 500e-9
    g = psd.FrequencyGrid.for_pupil(D, 120)
    dom = terms.controlled_domain(g, D, n_act, n_modes, [10 ** 4])
    w = psd.von_karman_opd(g.k, r0, 1e5)
    var = g.variance(terms.fitting_psd(w, dom)) + psd.tail_variance_opd(g.k_max, r0, 1e5)
    pitch = D / (n_act - 1)
    a = var * (2 * np.pi / lam) ** 2 / (pitch / r0) ** (5 / 3)
    assert 0.23 <= a <= 0.28
    if n_modes == 10 ** 6:
        cint, _ = integrate.quad(lambda t: np.cos(t) ** (5 / 3), 0, np.pi / 4)
        assert a == pytest.approx(0.023 * 8 * 0.6 * 2 ** (5 / 3) * cint, rel=0.02)


# --------------------------------------------------------------------------- controller
def test_controller_transfer_functions():
    # g = 1, d = 1: pure one-frame delay, |E|^2 = 4 sin^2(pi f T), noise gain 1.
    c = Integrator(1000.0, 1, 1.0)
    f = np.linspace(1, 499, 50)
    assert np.allclose(np.abs(c.rejection(f)) ** 2, 4 * np.sin(np.pi * f / 1000) ** 2)
    assert c.noise_gain == pytest.approx(1.0)
    # g = 0.5, d = 1: H = g z^-1 / (1 - (1-g) z^-1), sum h^2 = g / (2 - g) = 1/3
    assert Integrator(1000.0, 1, 0.5).noise_gain == pytest.approx(1 / 3, rel=1e-6)
    # noise gain = band average of |H|^2 (d = 2, g = 0.4)
    c2 = Integrator(2000.0, 2, 0.4)
    ff = (np.arange(20000) + 0.5) / 20000 * 2000 - 1000
    assert np.mean(np.abs(c2.closed_loop(ff)) ** 2) == pytest.approx(c2.noise_gain, rel=1e-4)
    # stability: d = 2 is stable for g < 1 (z^2 - z + g = 0)
    assert Integrator(2000.0, 2, 0.95).is_stable
    assert not Integrator(2000.0, 2, 1.05).is_stable
    assert not Integrator(2000.0, 1, 2.1).is_stable
    assert abs(c.rejection(np.array([0.0]))[0]) == 0.0


def _one_layer_servo(rate, delay, gain, grid, l0=1e5, v=10.0, r0=0.2, big_domain=True):
    D = 8.0
    w = psd.von_karman_opd(grid.k, r0, l0)
    dom = np.ones(grid.k.shape, bool) if big_domain else terms.controlled_domain(grid, D, 41, 1200, [60])
    ctl = Integrator(rate, delay, gain)
    s = terms.servo_psd(grid, w, dom, ctl, np.array([1.0]), np.array([v]), np.array([0.0]))
    var = grid.variance(s) * (2 * np.pi / 500e-9) ** 2
    if big_domain:   # beyond the grid 2(1 - cos(2 pi k v tau)) averages to 2
        var += 2 * psd.tail_variance_opd(grid.k_max, r0, l0) * (2 * np.pi / 500e-9) ** 2
    return var


def test_pure_delay_law():
    # SPEC 9: a pure delay tau leaves D(v tau) = 6.88 (v tau / r0)^(5/3) = (tau/tau0)^(5/3) rad^2,
    # tau0 = 0.314 r0 / v (Kolmogorov; the von Karman D(v tau) for finite L0). The integrator with
    # g = 1, d = 1 is exactly a one-frame delay, so its servo-lag error over the whole grid must be
    # the von Karman D(v tau) (L0 = 20 m; grid 64 m wide, 1024 points: 4 %), and D(v tau) tends
    # to the (tau/tau0)^(5/3) law as L0 grows (test_structure_function_kolmogorov).
    r0, v, l0 = 0.2, 10.0, 20.0
    g = psd.FrequencyGrid(n=1024, dk=1 / 64.0)
    for rate in (25.0, 50.0, 200.0):
        var = _one_layer_servo(rate, 1, 1.0, g, l0=l0, v=v, r0=r0)
        assert var == pytest.approx(_radial_structure_function(v / rate, r0, l0, 500e-9), rel=0.04)
    tau0 = 0.314 * r0 / v
    assert _radial_structure_function(v / 50.0, r0, 1e7, 500e-9) == pytest.approx((1 / 50.0 / tau0) ** (5 / 3), rel=0.01)


def test_servo_scaling_with_rate_and_delay():
    # Inside a DM-limited domain (|k| v tau << 1) the delay error is (2 pi)^2 tau^2 <(k.v)^2 W>:
    # halving the rate multiplies it by 4 (rel 5 %).
    g = psd.FrequencyGrid.for_pupil(8.0, 120)
    a = _one_layer_servo(4000.0, 1, 1.0, g, big_domain=False)
    b = _one_layer_servo(2000.0, 1, 1.0, g, big_domain=False)
    assert b / a == pytest.approx(4.0, rel=0.05)
    # the 2-frame delay, gain 0.4 loop lags more than the 1-frame, gain 1 loop
    c = _one_layer_servo(2000.0, 2, 0.4, g, big_domain=False)
    assert c > 2 * b


# --------------------------------------------------------------------------- noise
def test_noise_inverse_photons():
    # SPEC 9: photon noise variance ~ 1/N. Read noise off: exact; with read noise the per-frame
    # variance is a/N + b/N^2 (p sigma_e^2 / n_ph).
    base = ["fidelity=paper", "xao.rwfs.detector.read_noise_e=0", "xao.bwfs.detector.read_noise_e=0"]
    v1 = FourierModel(_cfg(*base)).psd_terms()["noise"]
    v2 = FourierModel(_cfg(*base, "xao.rwfs.detector.flux_photons_per_ms=8.2e5",
                           "xao.bwfs.detector.flux_photons_per_ms=2.6e5")).psd_terms()["noise"]
    assert v1.sum() > 0
    assert v2.sum() / v1.sum() == pytest.approx(0.5, rel=1e-9)
    off = FourierModel(_cfg("noise.enabled=false")).psd_terms()["noise"]
    assert off.sum() == 0.0


def test_pyramid_noise_matches_p3_form():
    # Unmodulated pyramid: s^2 = |Sx|^2 + |Sy|^2 = 2 off the axes, so the per-frame noise PSD is
    # d^2 (F/n_ph) / (2 Av^2) (TIPTOP P3's pyramid noise), times the noise gain.
    wfs = terms.WfsModel("pyramid", 1600e-9, 60, 8.0, 50.0, 50.0 * 3600 / 64 * 30, 1.3, 0.0, sides=3)
    assert wfs.photons_per_subap == pytest.approx(30.0)
    d = wfs.pitch_m
    kx, ky = np.array([0.3]), np.array([0.7])
    s2 = wfs.sensitivity2(kx, ky) * wfs.pixel_filter(kx, ky) ** 2
    assert wfs.noise_factor / s2[0] == pytest.approx(d * d * 1.3 / 30 / (2 * wfs.pixel_filter(kx, ky)[0] ** 2))
    # modulation reduces the low-order sensitivity: s ~ (2/pi) k / u_m below u_m
    mod = terms.WfsModel("pyramid", 1600e-9, 60, 8.0, 50.0, 1e5, modulation_lod=3.0)
    k = np.array([0.5 / 8.0])
    assert mod.sensitivity2(k, k)[0] == pytest.approx(2 * (2 / np.pi * np.arcsin(1 / 6)) ** 2)


def test_zernike_sensitivity():
    # Clear pupil, tiny dot b0 -> 0: s -> 0; pi/2 with b0 = 1 everywhere is the optimum s = 2
    # (Chambouleyron et al. 2023). For the pi/8 B-WFS on a clear pupil with the 1.06 lambda/D dot,
    # b0(0) = 1 - J0(pi 1.06 / 2) = 0.61 so s^2 ~ (2 * 0.6 * sin(pi/8))^2 = 0.2 (0.1-0.3).
    p = make_circular_pupil(64, supersampling=1).transmission.reshape(64, 64)
    s2 = terms.zernike_sensitivity2(p, np.pi / 8, 1.06)
    assert 0.1 < s2 < 0.3
    s2_half = terms.zernike_sensitivity2(p, np.pi / 2, 1.06)
    assert s2_half / s2 > 5                        # pi/2 is much more sensitive than pi/8
    assert s2_half < 4.0                           # never above the fundamental limit s = 2


# --------------------------------------------------------------------------- coupling
def test_airy_into_gaussian_fiber():
    # SPEC 9: clear circular pupil into a Gaussian fiber: 0.8145 at the best width w = 0.8947 R,
    # eta = 2 (1 - exp(-b^2))^2 / b^2, b = R / w. Binary 64 px pupil, no turbulence (Gamma = 1).
    n = 64
    p = make_circular_pupil(n, supersampling=1).transmission.reshape(n, n)
    etas = []
    for wr in (0.85, 0.8947, 0.95):
        u, t = fc.gaussian_fiber_weights(p, 8.0, [730e-9], wr * 4.0, np.zeros((1, 2)))
        c = fc.CoherenceCoupling.from_weights(p, u, t, [730e-9])
        etas.append(c.couple(np.ones((1, 2 * n, 2 * n)))[0][0, 0])
    assert etas[1] == pytest.approx(0.8145, abs=5e-4)
    assert etas[1] > etas[0] and etas[1] > etas[2]


def _random_screens(w_opd, grid, lam, n_px, n_screens, rng):
    """Periodic Gaussian phase screens [rad] with the OPD PSD ``w_opd`` (cropped to n_px)."""
    n = grid.n
    amp = np.sqrt(np.fft.ifftshift(w_opd)) * grid.dk * (2 * np.pi / lam)
    out = np.empty((n_screens, n_px, n_px))
    for i in range(n_screens):
        c = rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))
        out[i] = np.real(np.fft.fft2(c * amp))[:n_px, :n_px]
    return out


def test_coherence_coupling_matches_monte_carlo():
    # <eta> from the coherence equals the average instantaneous coupling of Gaussian screens with
    # the same PSD (exact for the periodic screens; 4 sigma of the Monte-Carlo mean + 2 %).
    n = 32
    pupil = make_pupil(n)
    lam = 730e-9
    ifu = PiaanIFU(pupil, wavelengths_m=[lam], supersampling=2)
    cc = fc.from_piaan(ifu)
    g = psd.FrequencyGrid.for_pupil(8.0, n)
    # a corrected-looking residual: 0.4 rad^2 mostly at low order plus a high-order floor
    w = psd.von_karman_opd(g.k, 0.5, 20.0) * psd.piston_filter(g.k, 8.0)
    w *= np.where(g.k * 8.0 < 6, 0.05, 1.0)
    gam = np.exp(-0.5 * psd.structure_function(w, g, lam))[None]
    rs_pred, rp_pred = cc.couple(gam)
    rng = np.random.default_rng(3)
    screens = _random_screens(w, g, lam, n, 400, rng).reshape(400, 1, n * n)
    rs, rp = ifu.couple(screens)
    for pred, mc in ((rs_pred, rs), (rp_pred[1:], rp[:, 1:])):
        mean = mc.mean(axis=0)
        err = mc.std(axis=0) / math.sqrt(mc.shape[0])
        assert np.all(np.abs(mean - pred) <= 4 * err + 0.02 * pred), (mean, pred, err)


# --------------------------------------------------------------------------- whole model
def test_model_terms_and_record():
    cfg = _cfg("fidelity=paper")
    ds = simulate_fourier(cfg)
    assert str(ds["status"].values) == "ok"
    for name in ("rho_star", "rho_planet", "strehl", "wfe_nm", "wfe_low_order_nm", "psf_730", "wfe_term_nm"):
        assert name in ds and ds[name].attrs["units"] == record.VARIABLES[name][1]
    wt = ds["wfe_term_nm"].values                      # (term, wavelength)
    assert wt.shape == (len(TERMS), 5) and np.all(np.isfinite(wt))
    # terms add in variance; the total is the record's wfe at lambda0 = 730 nm
    # (servo_dar is signed: sign(v) sqrt(|v|))
    var_t = np.sign(wt) * wt ** 2
    assert math.sqrt(np.sum(var_t[:, 2])) == pytest.approx(float(ds["wfe_nm"].values), rel=1e-9)
    # Marechal Strehl from the total variance, growing with wavelength
    tot = np.sqrt(np.sum(var_t, axis=0)) * 1e-9
    lam = ds["wavelength"].values
    assert np.allclose(ds["strehl"].values, np.exp(-(2 * np.pi * tot / lam) ** 2))
    assert np.all(np.diff(ds["strehl"].values) > 0)
    # no DAR at zenith; the long-exposure PSF peak is close to the Strehl (coherent core + halo)
    assert np.all(wt[TERMS.index("dar")] == 0) and np.all(wt[TERMS.index("servo_dar")] == 0)
    psf = ds["psf_730"].values
    assert psf.max() == pytest.approx(float(ds["strehl"].values[2]), rel=0.05)
    # couplings: planet ~ Strehl x flat coupling (0.5), star leak between the design leak and 1e-2
    rp = ds["rho_planet"].values[1:]
    assert np.all((rp > 0.2) & (rp < 0.55))
    rs = ds["rho_star"].values[1:]
    assert np.all((rs > 1e-6) & (rs < 1e-2))
    assert np.isnan(ds["rho_planet"].values[0]).all()


def test_dar_and_chromatism_physics():
    m1 = FourierModel(_cfg("airmass=2.0")).evaluate()
    m0 = FourierModel(_cfg("airmass=2.0", "atmosphere.chromatic_shift=false")).evaluate()
    dar = m1.wfe_terms_nm["dar"]
    assert np.all(m0.wfe_terms_nm["dar"] == 0) and np.all(m0.wfe_terms_nm["servo_dar"] == 0)
    assert np.all(dar > 0)
    assert dar[0] > dar[-1]                # 620 nm is farther from both WFS bands than 840 nm
    # dar is the DAR of a perfect temporal response, servo_dar the lag x DAR cross-term;
    # together with servo_lag they are exactly the servo+DAR PSD (the total is unchanged)
    mod = FourierModel(_cfg("airmass=2.0"))
    t = mod.psd_terms()
    c, bd, rd = mod.domains()
    lay = mod.layers
    both = np.zeros_like(t["dar"])
    for dom, wfs, ctl in ((rd, mod.wfs_r, mod.ctrl_r), (bd, mod.wfs_b, mod.ctrl_b)):
        for i, lam in enumerate(mod.wavelengths_m):
            sh = inputs.dar_shifts_m(lay, wfs.wavelength_m, lam, mod.c.atmosphere)
            both[i] += terms.servo_dar_psd(mod.grid, mod.open_loop_psd(), dom, ctl, lay.weights,
                                           lay.vx_mps, lay.vy_mps, sh)
    np.testing.assert_allclose((t["servo_lag"] + t["dar"] + t["servo_dar"]).sum(axis=(1, 2)),
                               both.sum(axis=(1, 2)), rtol=1e-10)
    # a (nearly) lag-free loop: the cross-term 2 Re{E^* (e^{-ia} - 1)} vanishes with E, dar stays
    fast = FourierModel(_cfg("airmass=2.0", "xao.rate_hz=1e7")).evaluate().wfe_terms_nm
    assert np.all(np.abs(fast["servo_dar"]) < 0.05 * fast["dar"])
    np.testing.assert_allclose(fast["dar"], dar, rtol=1e-9)
    # chromatism: ((n_s - n_w)/(n_w - 1))^2 of the corrected power, largest at 620 nm
    ch = m1.wfe_terms_nm["chromatism"]
    assert ch[0] > ch[-1] > 0
    # worse turbulence at airmass 2 than 1 (r0 X^-3/5): fitting grows as X^(1/2)
    f1 = FourierModel(_cfg()).evaluate().wfe_terms_nm["fitting"][0]
    assert m1.wfe_terms_nm["fitting"][0] / f1 == pytest.approx(2 ** 0.5, rel=0.03)


@pytest.mark.filterwarnings("ignore:Mean of empty slice")
def test_unstable_loop_is_diverged():
    ds = simulate_fourier(_cfg("xao.delay_frames=2", "xao.gain=1.0"))
    assert str(ds["status"].values) == "diverged"
    assert np.isnan(ds["rho_star"].values).all()


def test_compare_with_fourier_identity():
    cfg = _cfg("condition=p90")
    rec = simulate_fourier(cfg)
    cmp = compare_with_fourier(rec, configs=[cfg])
    for q in ("wfe_nm_ratio", "rho_star_mean_ratio", "rho_planet_mean_ratio", "strehl_ratio"):
        assert np.allclose(cmp[q].values, 1.0)
    # a store-like dataset with a run dimension and config_yaml
    ds = rec.expand_dims(run=["a"]).assign(config_yaml=("run", [yaml.safe_dump(cfg)]))
    cmp2 = compare_with_fourier(ds)
    assert cmp2.sizes["run"] == 1 and np.allclose(cmp2["wfe_nm_ratio"].values, 1.0)


def test_cli_fourier(capsys):
    assert fourier_main(types.SimpleNamespace(overrides=["condition=p25"], json=True)) == 0
    d = json.loads(capsys.readouterr().out)
    assert set(d["wfe_terms_nm"]) == set(TERMS)
    assert 0 < d["strehl"]["730nm"] < 1 and d["rho_planet_mean"] > 0
    assert fourier_main(types.SimpleNamespace(overrides=[], json=False)) == 0
    out = capsys.readouterr().out
    assert "servo_lag" in out and "rho_star" in out


def _measured_sensitivity2(wfs, lam, pupil, kx_d, ky_d, a=0.02):
    """Photon-noise sensitivity^2 of an e2e WFS for a Fourier mode (kx_d, ky_d cycles per pupil):
    ``sum_p (dI_p/da)^2 / I0_p`` with I the photon fraction per pixel (cos and sin averaged)."""
    t = np.asarray(pupil.transmission)
    x, y = np.asarray(pupil.grid.x), np.asarray(pupil.grid.y)
    out = 0.0
    for ph in (0.0, np.pi / 2):
        m = np.cos(2 * np.pi * (kx_d * x + ky_d * y) / pupil.diameter_m + ph)
        m /= np.sqrt(np.sum(t ** 2 * m ** 2) / np.sum(t ** 2))
        img = [wfs.image((s * a * m * lam / (2 * np.pi)).astype(np.float32)).astype(float) for s in (1, -1, 0)]
        d = (img[0] - img[1]) / (2 * a)
        ok = img[2] > 1e-9
        out += 0.5 * np.sum(d[ok] ** 2 / img[2][ok])
    return out


def test_sensitivity_model_matches_e2e_sensors():
    # The Fourier model's photon-noise sensitivities against the e2e sensor optics
    # (ristretto_grid.wfs): pi/8 Zernike (1.06 lambda/D dot) and the unmodulated 3-sided pyramid,
    # pixel integration included, at 3 and 8 cycles per pupil. Tolerance 25 % (measured at 120 px:
    # ZWFS 0.11-0.14 vs 0.125, pyramid 1.5-1.9 vs 2 Av^2).
    n, ns = 48, 24
    pupil = make_pupil(n)
    zw = ZernikeWFS(pupil, 925e-9, ns)
    pw = PyramidWFS(pupil, 1600e-9, ns, sides=3)
    s2z = terms.zernike_sensitivity2(np.asarray(pupil.transmission).reshape(n, n), np.pi / 8, 1.06)
    model_p = terms.WfsModel("pyramid", 1600e-9, ns, 8.0, 50.0, 1e5, sides=3)
    for kd in ((3.0, 1.0), (7.0, 3.0)):
        kx, ky = np.array([kd[0] / 8.0]), np.array([kd[1] / 8.0])
        av2 = model_p.pixel_filter(kx, ky)[0] ** 2
        assert _measured_sensitivity2(zw, 925e-9, pupil, *kd) == pytest.approx(s2z * av2, rel=0.25)
        assert _measured_sensitivity2(pw, 1600e-9, pupil, *kd) == pytest.approx(
            model_p.sensitivity2(kx, ky)[0] * av2, rel=0.25)


# --------------------------------------------------------------------------- index chromatism
def test_index_chromatism_scales_the_fitting_error_and_switches_with_the_e2e_key():
    """atmosphere.index_chromatism: the e2e scales every row's OPD, the uncontrolled
    part included, by r = (n(lambda)-1)/(n(lambda_rwfs)-1). The Fourier model does the same: its
    fitting PSD at lambda is r^2 times the R-WFS's, its chromatism term lives in the controlled
    domain; with the switch off both are achromatic (docs/findings/control-fourier.md)."""
    base = ["condition=p50", "airmass=1.25", "fidelity=quick"]
    on, off = _cfg(*base), _cfg(*base, "atmosphere.index_chromatism=false")
    m_on, m_off = FourierModel(on), FourierModel(off)
    t_on, t_off = m_on.psd_terms(), m_off.psd_terms()
    g = m_on.grid
    n_r = inputs.refractivity(m_on.wfs_r.wavelength_m, m_on.c.atmosphere)
    for i, lam in enumerate(m_on.wavelengths_m):
        r = inputs.refractivity(lam, m_on.c.atmosphere) / n_r
        assert g.variance(t_on["fitting"][i]) == pytest.approx(r ** 2 * g.variance(t_off["fitting"][i]), rel=1e-9)
        assert g.variance(t_off["chromatism"][i]) == 0.0
        assert g.variance(t_on["chromatism"][i]) > 0.0
        assert 1.005 < r < 1.03        # 620-840 nm against the R-WFS band (Ciddor)
    for name in ("aliasing", "servo_lag", "noise", "dar"):
        np.testing.assert_array_equal(t_on[name], t_off[name])


def test_per_sensor_noise_switches_reach_the_fourier_noise_term():
    base = ["condition=p50", "airmass=1.25", "fidelity=quick"]
    full = FourierModel(_cfg(*base)).evaluate().wfe_terms_nm["noise"][0]
    none = FourierModel(_cfg(*base, "noise.rwfs=false", "noise.bwfs=false")).evaluate().wfe_terms_nm["noise"][0]
    r_only = FourierModel(_cfg(*base, "noise.bwfs=false")).evaluate().wfe_terms_nm["noise"][0]
    b_only = FourierModel(_cfg(*base, "noise.rwfs=false")).evaluate().wfe_terms_nm["noise"][0]
    assert none == 0.0 and 0 < r_only < full and 0 < b_only < full
    assert r_only ** 2 + b_only ** 2 == pytest.approx(full ** 2, rel=1e-9)    # separate domains: variances add
