"""Atmosphere: profiles, scalings, von Karman frozen-flow screens and their DAR sampling.

Statistical tests use small pupils (16-32 px) and a few seeds; their tolerances are set from
the spread measured over independent seed sets (stated at each test).  The deterministic
"ensemble" tests compute the exact ensemble structure function of the discrete generator
(its spectral weights) times the transfer function of the sub-pixel interpolator.
"""
import numpy as np
import pytest

from ristretto_grid.optics import atmosphere as A
from ristretto_grid.optics import refraction as R
from ristretto_grid.optics.pupil import make_pupil

L0 = 20.0


def _one_layer(speed=10.0, direction=0.0, height=0.0):
    return A.LayerProfile(np.array([height]), np.array([1.0]), np.array([speed]), np.array([direction]))


def _phase(atm, t, w=0):
    """Phase [rad] at 500 nm of wavelength row w at time t, as an (n, n) map."""
    n = atm.n_px
    return atm.opd_m(t)[w].reshape(n, n).astype(float) * 2 * np.pi / 500e-9


def _sf_mc(atm, times, seps):
    """Structure function from x and y pixel differences of the maps at ``times``."""
    num = np.zeros(len(seps))
    den = np.zeros(len(seps))
    for t in times:
        o = _phase(atm, t)
        for i, s in enumerate(seps):
            dx = o[:, s:] - o[:, :-s]
            dy = o[s:, :] - o[:-s, :]
            num[i] += np.sum(dx ** 2) + np.sum(dy ** 2)
            den[i] += dx.size + dy.size
    return num, den


# ---------------------------------------------------------------- scalings (exact functions)
def test_r0_scalings():
    # r0 = 0.976 * 500 nm / seeing (SPEC section 1): 0.76" -> 0.1324 m
    assert A.r0_m(0.76) == pytest.approx(0.976 * 500e-9 / (0.76 * np.pi / 180 / 3600))
    assert A.r0_m(0.76) == pytest.approx(0.1324, abs=1e-4)
    # lambda^(6/5) and airmass^(-3/5)
    assert A.r0_m(0.76, 1600e-9) / A.r0_m(0.76) == pytest.approx((1600 / 500) ** 1.2)
    assert A.r0_m(0.76, airmass=2.0) / A.r0_m(0.76) == pytest.approx(2 ** -0.6)
    assert A.r0_m(0.5, 2.2e-6, 1.5) == pytest.approx(A.r0_m(0.5) * 4.4 ** 1.2 * 1.5 ** -0.6)
    # tau0 = 0.314 r0 / v_eff (SPEC section 9)
    assert A.tau0_s(0.1324, 9.5) == pytest.approx(0.314 * 0.1324 / 9.5)
    with pytest.raises(ValueError):
        A.r0_m(0.76, airmass=0.9)


def test_effective_wind_definition():
    # v_eff = (sum w v^(5/3))^(3/5); a single speed is its own v_eff; scaling is linear
    assert A.effective_wind_mps([0.3, 0.7], [10.0, 10.0]) == pytest.approx(10.0)
    w, v = np.array([0.59, 0.41]), np.array([6.6, 17.5])
    assert A.effective_wind_mps(w, v) == pytest.approx((0.59 * 6.6 ** (5 / 3) + 0.41 * 17.5 ** (5 / 3)) ** 0.6)
    assert A.effective_wind_mps(w, 2 * v) == pytest.approx(2 * A.effective_wind_mps(w, v))


@pytest.mark.parametrize("profile", ["paranal10", "paranal9"])
@pytest.mark.parametrize("condition,wind", [("p10", 5.2), ("p50", 9.5), ("p90", 15.0)])
def test_scaled_profile_has_condition_wind(profile, condition, wind):
    # SPEC section 1: every layer scaled by v_target / v_eff -> v_eff equals the condition's wind
    from ristretto_grid.config import compose
    cfg = compose([f"atmosphere={profile}", f"condition={condition}"])
    prof = A.scale_winds(A.layer_profile(cfg.atmosphere), cfg.condition.wind_mps)
    assert prof.fractions.sum() == pytest.approx(1.0)
    assert prof.v_eff_mps == pytest.approx(wind, rel=1e-12)
    assert cfg.condition.wind_mps == wind


def _paranal10():
    """The 10-layer Paranal profile as the config tree has it (conf/atmosphere_profile/)."""
    from ristretto_grid.config import compose
    return compose(["atmosphere=paranal10"]).atmosphere


def test_paranal10_unscaled_veff():
    # the TIPTOP 10-layer profile's own 5/3-moment speed (hand sum: 8.97 m/s)
    p = A.layer_profile(_paranal10())
    assert p.v_eff_mps == pytest.approx(8.97, abs=0.01)


def test_nine_layer_interpolated_winds():
    # SPEC section 1: the 9-layer profile takes the 10-layer winds interpolated at its heights.
    # Hand values (linear in height; direction of the interpolated wind vector):
    #   47 m: between 30 m (6.6, 0 deg) and 140 m (5.9, 0 deg): t = 17/110 -> 6.4918 m/s, 0 deg
    #   140..4500 m: exact heights of the 10-layer profile
    #   9000 m: between 7750 m (10.2, 90 deg) and 11000 m (14.3, 0 deg): t = 1250/3250
    #           speed 10.2 + t 4.1 = 11.7769; vector (t 14.3, (1-t) 10.2) -> atan2 = 48.77 deg
    #   18000 m: above the highest layer: clamped to 14000 m (17.5, 0 deg)
    from ristretto_grid.config import compose
    a = compose(["atmosphere=paranal9"]).atmosphere
    assert a.speeds_mps is None and a.directions_deg is None
    p = A.layer_profile(a)
    t = 1250 / 3250
    exp_speed = [6.6 - 17 / 110 * 0.7, 5.9, 5.1, 4.5, 5.1, 8.3, 16.3, 10.2 + t * 4.1, 17.5]
    exp_dir = [0, 0, 0, 0, 90, -90, -90, np.rad2deg(np.arctan2((1 - t) * 10.2, t * 14.3)), 0]
    np.testing.assert_allclose(p.speeds_mps, exp_speed, rtol=1e-12)
    np.testing.assert_allclose(p.directions_deg, exp_dir, atol=1e-9)
    assert p.directions_deg[7] == pytest.approx(48.77, abs=0.01)
    np.testing.assert_allclose(p.fractions.sum(), 1.0)


# ---------------------------------------------------------------- exact ensemble statistics
class _Ensemble:
    """Exact ensemble structure function [rad^2 for r0 = 1 m] of the screens of ``atm``
    sampled at pupil pitch with a sub-pixel offset ``frac_px`` = (fy, fx) pupil pixels:
    2 sum_f w(f) |H(f)|^2 (1 - cos 2 pi f.r), w the generator's weights
    (``_generator_weights``: FFT grid + subharmonics), H the bilinear transfer function at
    the fine-grid fraction of the offset (separable: H(f) = hx(fx) hy(fy))."""

    def __init__(self, atm):
        self.k, self.dlt, self.dpx = atm.oversampling, atm.fine_pixel_m, atm.pixel_m
        ny, nx = atm._generation_box(atm._fine_shape[0])
        fx, fy, w = A._generator_weights(ny, nx, self.dlt, atm.outer_scale_m)
        self.w_grid = w[:ny * nx].reshape(ny, nx)
        self.fx1, self.fy1 = fx[:nx], fy[:ny * nx:nx]
        self.sub = fx[ny * nx:], fy[ny * nx:], w[ny * nx:]
        self.variance = w.sum()

    def _h(self, f, frac):
        a = (self.k * frac) % 1.0
        return 1 - 2 * a * (1 - a) * (1 - np.cos(2 * np.pi * f * self.dlt))

    def sf(self, r_px, axis, frac_px=(0.0, 0.0)):
        r = r_px * self.dpx
        hy, hx = self._h(self.fy1, frac_px[0]), self._h(self.fx1, frac_px[1])
        if axis == 1:    # separation along x
            d = 2 * np.sum(hx * (1 - np.cos(2 * np.pi * self.fx1 * r)) * (hy @ self.w_grid))
        else:
            d = 2 * np.sum(hy * (1 - np.cos(2 * np.pi * self.fy1 * r)) * (self.w_grid @ hx))
        sfx, sfy, sw = self.sub
        fa = sfx if axis == 1 else sfy
        d += 2 * np.sum(sw * self._h(sfx, frac_px[1]) * self._h(sfy, frac_px[0]) * (1 - np.cos(2 * np.pi * fa * r)))
        return d


@pytest.fixture(scope="module")
def paper_sampled():
    """Screens at the paper sampling (120 px across 8 m): x4 oversampled and plain bilinear."""
    pup = make_pupil(120)
    mk = lambda sp: A.Atmosphere(pup, _one_layer(), 0.1, [500e-9], duration_s=1.0, outer_scale_m=L0,
                                 subpixel=sp, enabled=False)     # geometry only, no screens drawn
    return _Ensemble(mk("oversampled")), _Ensemble(mk("bilinear"))


def test_generator_variance_and_structure_function_exact(paper_sampled):
    # The generator's ensemble variance sum(w) vs von Karman 0.0863 (L0/r0)^(5/3)
    # (= D(inf)/2; Conan 2000) and its structure function at integer fine offsets vs
    # D_vK(r) (hcipy.phase_structure_function_von_karman form) at 2..119 px.  Tolerances:
    # 1.5 % on the variance (the subharmonics are an approximation of the power below the
    # fundamental of the 28.8 x 38.4 m box), 1 % on D from 2 px up.
    ens, _ = paper_sampled
    assert ens.variance == pytest.approx(A.von_karman_variance(1.0, L0), rel=0.015)
    assert A.von_karman_variance(1.0, L0) == pytest.approx(0.0863 * L0 ** (5 / 3), rel=2e-3)
    for r_px in (2, 4, 8, 30, 60, 119):
        th = A.von_karman_structure_function(r_px * ens.dpx, 1.0, L0)
        for axis in (0, 1):
            assert ens.sf(r_px, axis) == pytest.approx(th, rel=0.01)


def test_von_karman_theory_limits():
    # small r: D_vK / [6.88 (r/r0)^(5/3)] = 1 - 1.4850 (r/L0)^(1/3) + O((r/L0)^2) (series of
    # x^(5/6) K_5/6(x); 1.4850 = 2^(5/3) Gamma(11/6) / (4 Gamma(7/6)) (2 pi)^(1/3)): checks the
    # 6.88 prefactor and the L0 correction, which is large even at r = 1 cm (-12 %);
    # large r: D -> 2 sigma^2
    from scipy.special import gamma
    c = 2 ** (5 / 3) * gamma(11 / 6) / (4 * gamma(7 / 6)) * (2 * np.pi) ** (1 / 3)
    assert c == pytest.approx(1.4850, abs=1e-4)
    r = np.array([1e-3, 1e-2])
    ratio = A.von_karman_structure_function(r, 1.0, L0) / (6.88 * r ** (5 / 3))
    np.testing.assert_allclose(ratio, 1 - c * (r / L0) ** (1 / 3), atol=2e-3)
    assert ratio[1] == pytest.approx(0.88, abs=0.01)
    assert A.von_karman_structure_function(1e4, 1.0, L0) == pytest.approx(2 * A.von_karman_variance(1.0, L0), rel=1e-6)


@pytest.mark.parametrize("frac", [(0.0, 0.5), (0.5, 0.5), (0.125, 0.125), (0.375, 0.125), (0.3, 0.7)])
def test_subpixel_translation_keeps_structure_function(paper_sampled, frac):
    # Requirement: the translated screens' structure function within 5 %
    # of theory at 2, 4, 8 px for arbitrary sub-pixel offsets (x4-oversampled screens with
    # bilinear weights).
    ens, _ = paper_sampled
    for r_px in (2, 4, 8):
        th = A.von_karman_structure_function(r_px * ens.dpx, 1.0, L0)
        for axis in (0, 1):
            assert abs(ens.sf(r_px, axis, frac) / th - 1) < 0.05


def test_plain_bilinear_fails_the_requirement(paper_sampled):
    # The measurement that chose the method: bilinear interpolation of a pupil-sampled screen
    # smooths it.  At a half-pixel offset (0.5, 0.5) its structure function is low by 17.7 % at
    # 2 px, 7.9 % at 4 px, 3.4 % at 8 px (and by 2.8 % at 2 px even at integer offsets: no
    # power above the pupil Nyquist).  It must fail the 5 % requirement at 2 and 4 px.
    _, bil = paper_sampled
    err = {r: bil.sf(r, 1, (0.5, 0.5)) / A.von_karman_structure_function(r * bil.dpx, 1, L0) - 1
           for r in (2, 4, 8)}
    assert err[2] == pytest.approx(-0.177, abs=0.01)
    assert err[4] == pytest.approx(-0.079, abs=0.01)
    assert err[2] < -0.05 and err[4] < -0.05 and abs(err[8]) < 0.05


def test_generator_spectrum_monte_carlo():
    # The FFT part of the generator alone (no subharmonics): the mean periodogram of 300
    # screens equals the intended weights PSD dfx dfy per frequency, including the
    # self-conjugate columns fx = 0 and Nyquist of the real transform (which need a sqrt(2);
    # without it they come out at 0.5).  Tolerance 5 %: sums over 31-32 bins of 300
    # realisations have ~1 % noise.
    n, L0_ = 32, 20.0
    rng = np.random.default_rng(5)
    scr = np.array([A._von_karman_screen((n, n), (n, n), 1.0, L0_, rng, n_sub=0) for _ in range(300)], float)
    per = np.mean(np.abs(np.fft.fft2(scr)) ** 2, axis=0) / n ** 4
    w = A._generator_weights(n, n, 1.0, L0_, 0)[2][:n * n].reshape(n, n)
    for sl in (np.s_[1:, 0], np.s_[:, n // 2], np.s_[:, 1:n // 2], np.s_[:, n // 2 + 1:]):
        assert per[sl].sum() / w[sl].sum() == pytest.approx(1.0, abs=0.05)


def test_generator_subharmonics_monte_carlo():
    # Subharmonics restore the power below the box fundamental: on a 32 m box with L0 = 100 m
    # the structure function at 16 m of the periodic part alone is 37 % low; 300 full screens
    # must match the ensemble prediction of the generator's weights with subharmonics (8 %:
    # two seed sets gave -2.8 % and -0.6 %).
    n, L0_ = 32, 100.0
    rng = np.random.default_rng(6)
    scr = np.array([A._von_karman_screen((n, n), (n, n), 1.0, L0_, rng) for _ in range(300)], float)
    r = 16
    mc = 0.5 * (np.mean((scr[:, :, r:] - scr[:, :, :-r]) ** 2) + np.mean((scr[:, r:, :] - scr[:, :-r, :]) ** 2))

    def pred(n_sub):
        fx, fy, w = A._generator_weights(n, n, 1.0, L0_, n_sub)
        return np.sum(w * (2 - np.cos(2 * np.pi * fx * r) - np.cos(2 * np.pi * fy * r)))
    assert pred(0) / pred(3) < 0.7
    assert mc / pred(3) == pytest.approx(1.0, abs=0.08)


# ---------------------------------------------------------------- Monte Carlo on real screens
@pytest.fixture(scope="module")
def mc_screens():
    # 4 seeds x 37 footprints 8 m apart of a single 10 m/s layer, 32 px pupil
    pup = make_pupil(32)
    return [A.Atmosphere(pup, _one_layer(), 0.2, [500e-9], duration_s=30.0, outer_scale_m=L0, seed=s)
            for s in range(4)]


def test_structure_function_monte_carlo(mc_screens):
    # D(r) of the sampled OPD vs von Karman (L0 = 20 m) at 2, 4, 8 px (0.5, 1, 2 m).
    # Tolerance 8 %: five independent 4-seed sets scattered by +-2.5 % (3 sigma ~ 7 %).
    # Kolmogorov without L0 would be 16-31 % higher at these separations: the test tells them apart.
    seps = [2, 4, 8]
    num = np.zeros(3)
    den = np.zeros(3)
    for atm in mc_screens:
        n_, d_ = _sf_mc(atm, np.arange(0.0, 29.0, 0.8), seps)
        num += n_
        den += d_
    dpx = mc_screens[0].pixel_m
    for i, s in enumerate(seps):
        th = A.von_karman_structure_function(s * dpx, 0.2, L0)
        assert num[i] / den[i] == pytest.approx(th, rel=0.08)
        assert num[i] / den[i] < 0.9 * 6.88 * (s * dpx / 0.2) ** (5 / 3)


def test_multilayer_sum_has_total_r0():
    # Layers at r0 w^(-3/5) add up to the total r0 (sum r0_l^(-5/3) = r0^(-5/3)), whatever the
    # winds: 3 layers moving along x, y and the diagonal.  D of the summed OPD vs von Karman with
    # the total r0; 3 seeds; tolerance 10 % (four 3-seed sets scattered by -3 % .. +4 %).
    pup = make_pupil(32)
    prof = A.LayerProfile(np.array([0.0, 5e3, 12e3]), np.array([0.5, 0.3, 0.2]),
                          np.array([10.0, 12.0, 4.0]), np.array([0.0, 90.0, 45.0]))
    seps = [2, 4, 8]
    num, den = np.zeros(3), np.zeros(3)
    for seed in range(3):
        atm = A.Atmosphere(pup, prof, 0.2, [500e-9], duration_s=20.0, seed=seed)
        n_, d_ = _sf_mc(atm, np.arange(0.0, 20.0, 0.8), seps)
        num += n_
        den += d_
    th = A.von_karman_structure_function(np.array(seps) * pup.pixel_m, 0.2, L0)
    np.testing.assert_allclose(num / den, th, rtol=0.10)


def test_subpixel_monte_carlo_matches_ensemble(mc_screens):
    # Same footprints moved by 1/8 px (fine-grid half pixel, the worst bilinear case) and 1/2 px:
    # D(offset)/D(integer) from the same screens vs the exact ensemble prediction (noise cancels;
    # the ratio scattered by < 0.3 % over seed sets), and the absolute D within 5 % at 2, 4, 8 px.
    seps = [2, 4, 8]
    atm0 = mc_screens[0]
    dpx = atm0.pixel_m
    base = np.arange(0.0, 29.0, 0.8)
    ens = _Ensemble(atm0)
    res = {}
    for frac in (0.0, 0.125, 0.5):
        num = np.zeros(3)
        den = np.zeros(3)
        for atm in mc_screens:
            n_, d_ = _sf_mc(atm, base + frac * dpx / 10.0, seps)     # wind 10 m/s along +x
            num += n_
            den += d_
        res[frac] = num / den
    for frac in (0.125, 0.5):
        for i, s in enumerate(seps):
            pred = (ens.sf(s, 0, (0, frac)) + ens.sf(s, 1, (0, frac))) / (ens.sf(s, 0) + ens.sf(s, 1))
            assert res[frac][i] / res[0.0][i] == pytest.approx(pred, abs=0.01)
            th = A.von_karman_structure_function(s * dpx, 0.2, L0)
            assert abs(res[frac][i] / th - 1) < 0.05


def test_point_variance_monte_carlo():
    # Point variance of the OPD = von Karman sigma^2 = 0.0863 (L0/r0)^(5/3) (finite thanks to
    # L0).  10 seeds x 50 footprints 60 m apart (3 L0: independent); pupil-pitch screens
    # (subpixel="bilinear" at integer-pixel times: no interpolation).  Tolerance 15 %: about
    # three times the relative spread of the 10-seed mean over seed sets.
    pup = make_pupil(16)
    r0 = 0.5
    vals = []
    for seed in range(10):
        atm = A.Atmosphere(pup, _one_layer(speed=100.0), r0, [500e-9], duration_s=30.0,
                           outer_scale_m=L0, seed=seed, subpixel="bilinear")
        for t in np.arange(0.0, 30.0, 0.6):
            vals.append(np.mean(_phase(atm, t) ** 2))
    assert np.mean(vals) == pytest.approx(A.von_karman_variance(r0, L0), rel=0.15)


def test_screens_follow_airmass_scaling():
    # r0 -> r0 X^(-3/5): with the same seed and geometry (one wavelength = the reference, no
    # DAR) the OPD scales by X^(1/2) exactly, so D scales by X; and D at X = 2 matches
    # von Karman with r0 2^(-3/5) (Monte Carlo, 2 seeds, tolerance 12 %: spread ~ +-4 %).
    pup = make_pupil(32)
    kw = dict(duration_s=20.0, outer_scale_m=L0, reference_wavelength_m=500e-9)
    seps = [2, 4, 8]
    num1, num2, den = np.zeros(3), np.zeros(3), np.zeros(3)
    for seed in (11, 12):
        a1 = A.Atmosphere(pup, _one_layer(), 0.2, [500e-9], airmass=1.0, seed=seed, **kw)
        a2 = A.Atmosphere(pup, _one_layer(), 0.2, [500e-9], airmass=2.0, seed=seed, **kw)
        np.testing.assert_allclose(a2.opd_m(3.3), a1.opd_m(3.3) * np.sqrt(2.0), rtol=1e-5, atol=1e-12)
        times = np.arange(0.0, 19.0, 0.8)
        n1, d1 = _sf_mc(a1, times, seps)
        n2, _ = _sf_mc(a2, times, seps)
        num1 += n1
        num2 += n2
        den += d1
    np.testing.assert_allclose(num2 / num1, 2.0, rtol=1e-5)
    for i, s in enumerate(seps):
        th = A.von_karman_structure_function(s * pup.pixel_m, 0.2 * 2 ** -0.6, L0)
        assert num2[i] / den[i] == pytest.approx(th, rel=0.12)


# ---------------------------------------------------------------- frozen flow and geometry
@pytest.mark.parametrize("direction,axis", [(0.0, 1), (90.0, 0), (180.0, 1), (-90.0, 0)])
def test_frozen_flow_integer_pixel_move_is_exact(direction, axis):
    # pattern moves along +direction: OPD(x, t + dt) = OPD(x - v dt, t); v dt = 3 px here
    pup = make_pupil(32)
    atm = A.Atmosphere(pup, _one_layer(5.0, direction), 0.2, [500e-9], duration_s=1.0, seed=3)
    n, m = 32, 3
    dt = m * pup.pixel_m / 5.0
    a = _phase(atm, 0.1237)
    b = _phase(atm, 0.1237 + dt)
    sign = int(np.round(np.cos(np.deg2rad(direction)) if axis == 1 else np.sin(np.deg2rad(direction))))
    if sign > 0:
        moved, ref = (b[:, m:], a[:, :-m]) if axis == 1 else (b[m:, :], a[:-m, :])
    else:
        moved, ref = (b[:, :-m], a[:, m:]) if axis == 1 else (b[:-m, :], a[m:, :])
    np.testing.assert_allclose(moved, ref, rtol=0, atol=1e-5 * np.abs(a).max())
    assert np.abs(b - a).max() > 0.1 * np.abs(a).max()


def test_frozen_flow_subpixel_geometry():
    # Sub-pixel: the OPD at (x, t) is the fine screen bilinearly sampled at x - v t + d_lambda
    # (independent reference: scipy.ndimage.map_coordinates, order 1, physical coordinates).
    from scipy.ndimage import map_coordinates
    pup = make_pupil(16)
    prof = _one_layer(7.3, 33.0, height=8000.0)
    atm = A.Atmosphere(pup, prof, 0.2, [1600e-9, 700e-9], duration_s=0.5, seed=5, airmass=1.8,
                       parallactic_angle_rad=1.1)
    fine = atm.fine_screen(0).astype(float)
    n, k, dlt = 16, atm.oversampling, atm.fine_pixel_m
    x = (np.arange(n) - (n - 1) / 2) * atm.pixel_m
    X, Y = np.meshgrid(x, x)
    # output order is the pupil grid's (x fastest), coordinates its pixel centres
    np.testing.assert_allclose(pup.grid.x, X.ravel(), atol=1e-12)
    np.testing.assert_allclose(pup.grid.y, Y.ravel(), atol=1e-12)
    # fine-grid origin from t = 0, wavelength 0 (reference, no DAR): footprint (0,0) px at offsets
    off0 = atm.fine_offsets(0.0)[0, 0]
    y0 = Y[0, 0] - off0[0] * dlt
    x0 = X[0, 0] - off0[1] * dlt
    v = atm.velocities_mps[0]
    for t in (0.0, 0.01234, 0.3331, 0.5):
        opd = atm.opd_m(t)
        for w in range(2):
            d = atm.dar_offsets_m[0, w]
            px = (X - v[0] * t + d[0] - x0) / dlt
            py = (Y - v[1] * t + d[1] - y0) / dlt
            ref = map_coordinates(fine, [py.ravel(), px.ravel()], order=1, mode="nearest")
            np.testing.assert_allclose(opd[w], ref, rtol=0, atol=1e-5 * np.abs(fine).max())
    # a half-pixel move agrees with linear interpolation of the earlier map within the
    # interpolation error of a pupil-sampled map: E[e^2] = D(dx/2) - D(dx)/4 (~0.25 sqrt(D(dx)))
    a1 = A.Atmosphere(pup, _one_layer(10.0, 0.0), 0.2, [500e-9], duration_s=1.0, seed=2)
    dt = 0.5 * pup.pixel_m / 10.0
    errs = []
    for t in np.arange(0.0, 0.9, 0.05):
        a = _phase(a1, t)
        b = _phase(a1, t + dt)
        errs.append(np.mean((b[:, 1:] - 0.5 * (a[:, 1:] + a[:, :-1])) ** 2))
    dpx = pup.pixel_m
    expect = A.von_karman_structure_function(dpx / 2, 0.2, L0) - A.von_karman_structure_function(dpx, 0.2, L0) / 4
    assert 0.5 < np.mean(errs) / expect < 1.5


def test_no_repetition_over_the_run():
    # Screens never wrap: the last footprint is uncorrelated with the first (independent
    # von Karman samples 60 m apart: |corr| of tip-tilt-removed maps ~ 0.1, a repeated screen
    # gives 1) and with every earlier footprint at least one pupil away; time beyond the run raises.
    pup = make_pupil(32)
    atm = A.Atmosphere(pup, _one_layer(12.0, 0.0), 0.2, [500e-9], duration_s=5.0, seed=7)
    n = 32
    yy, xx = np.mgrid[:n, :n]
    basis = np.stack([np.ones(n * n), xx.ravel(), yy.ravel()], axis=1)

    def flat(o):
        o = o.ravel()
        return o - basis @ np.linalg.lstsq(basis, o, rcond=None)[0]

    last = flat(_phase(atm, 5.0))
    corrs = []
    for t in np.arange(0.0, 5.0 - 8.0 / 12.0, 0.1):
        e = flat(_phase(atm, t))
        corrs.append(np.dot(e, last) / np.sqrt(np.dot(e, e) * np.dot(last, last)))
    assert abs(corrs[0]) < 0.3
    assert np.max(np.abs(corrs)) < 0.5
    with pytest.raises(ValueError):
        atm.opd_m(5.01)
    with pytest.raises(ValueError):
        atm.opd_m(-0.01)


def test_seeds():
    pup = make_pupil(16)
    prof = A.scale_winds(A.layer_profile(_paranal10()), 9.5)
    mk = lambda s: A.Atmosphere(pup, prof, 0.13, [1600e-9, 620e-9], duration_s=0.2, seed=s, airmass=1.25)
    a, b, c = mk(1), mk(1), mk(2)
    np.testing.assert_array_equal(a.opd_m(0.1), b.opd_m(0.1))
    # independence judged on pixel differences (many degrees of freedom; the smooth large
    # scales of two independent 8 m maps can correlate by chance): |corr| ~ 0.03 expected
    hp = lambda f: np.diff(f, axis=1).ravel()
    x, z = a.fine_screen(0), c.fine_screen(0)
    assert x.shape == z.shape
    assert abs(np.corrcoef(hp(x), hp(z))[0, 1]) < 0.1
    # a Generator is accepted; layers draw from independent spawned streams
    g = A.Atmosphere(pup, prof, 0.13, [1600e-9], duration_s=0.2, seed=np.random.default_rng(4))
    assert np.std(g.opd_m(0.0)) > 0
    s0, s1 = a.fine_screen(0), a.fine_screen(1)
    m = min(s0.shape[0], s1.shape[0]), min(s0.shape[1], s1.shape[1])
    assert abs(np.corrcoef(hp(s0[:m[0], :m[1]]), hp(s1[:m[0], :m[1]]))[0, 1]) < 0.1


def test_each_wavelength_sees_its_dar_footprint():
    # One layer at 10 km, airmass 2, wind along the parallactic direction (35 deg): the 620 nm
    # footprint is the 1600 nm one displaced by s = dar_shift_m(10 km, 620, 1600, 60 deg) along
    # +u, so OPD_620(t) = OPD_1600(t - s/v).  Scan the time lag, refine by a parabola, and
    # compare the measured shift v tau with s (2 %: scan step 1 % of s); at that lag the maps agree.
    pup = make_pupil(32)
    ang = np.deg2rad(35.0)
    atm = A.Atmosphere(pup, _one_layer(10.0, 35.0, height=10e3), 0.2, [1600e-9, 620e-9], duration_s=0.2,
                       seed=9, airmass=2.0, parallactic_angle_rad=ang)
    s = R.dar_shift_m(10e3, 620e-9, 1600e-9, np.pi / 3)
    assert s == pytest.approx(atm.dar_shifts_m[0, 1])
    assert s > 0.04                                  # ~56 mm at airmass 2
    t0 = 0.1
    o620 = atm.opd_m(t0)[1].astype(float)
    o1600 = atm.opd_m(t0)[0].astype(float)
    assert np.std(o620 - o1600) > 0.02 * np.std(o1600)          # really a different footprint
    lags = np.linspace(0.0, 2 * s / 10.0, 201)
    res = np.array([np.mean((atm.opd_m(t0 - lag)[0] - o620) ** 2) for lag in lags])
    i = int(np.argmin(res))
    assert 2 <= i <= lags.size - 3          # minimum inside the scanned lags
    c = np.polyfit(lags[i - 2:i + 3], res[i - 2:i + 3], 2)
    lag = -c[1] / (2 * c[0])
    assert 10.0 * lag == pytest.approx(s, rel=0.02)
    assert np.sqrt(res[i]) < 0.05 * np.std(o620)
    # without the chromatic shift both wavelengths see the same footprint
    flat = A.Atmosphere(pup, _one_layer(10.0, 35.0, height=10e3), 0.2, [1600e-9, 620e-9], duration_s=0.2,
                        seed=9, airmass=2.0, parallactic_angle_rad=ang, chromatic_shift=False)
    o = flat.opd_m(t0)
    np.testing.assert_array_equal(o[0], o[1])


def test_disabled_gives_zero():
    pup = make_pupil(16)
    atm = A.Atmosphere(pup, _one_layer(), 0.1, [1600e-9, 620e-9], duration_s=1.0, enabled=False)
    out = np.full((2, 256), 7.0, dtype=np.float32)
    assert atm.opd_m(0.5, out) is out
    assert np.all(out == 0) and atm.nbytes == 0


def test_from_config():
    from ristretto_grid.config import SCIENCE_WAVELENGTHS_M, as_structured, compose, to_plain
    pup = make_pupil(16)
    wl = [1600e-9, 925e-9] + list(SCIENCE_WAVELENGTHS_M)
    cfg = compose(["condition=p75", "atmosphere=paranal9", "airmass=1.25", "seed=3"])
    c = as_structured(cfg)
    atm = A.Atmosphere.from_config(c.atmosphere, c.condition, pup, wl, 0.05, airmass=c.airmass, seed=c.seed,
                                   reference_wavelength_m=c.xao.rwfs.wavelength_m)
    assert atm.r0_m == pytest.approx(A.r0_m(0.96, airmass=1.25))
    assert atm.v_eff_mps == pytest.approx(11.7)
    assert atm.n_layers == 9 and atm.n_wavelengths == 7
    np.testing.assert_allclose(atm.distances_m, np.array(cfg.atmosphere.heights_m) * 1.25)
    assert atm.subpixel == "oversampled" and atm.outer_scale_m == 20.0
    # the R-WFS beam is the reference (no shift); bluer wavelengths shift more
    assert np.all(atm.dar_shifts_m[:, 0] == 0) and np.all(np.diff(atm.dar_shifts_m[-1, 2:]) < 0)
    assert atm.opd_m(0.05).shape == (7, 256)
    # same config, same screens (a plain dict through for_run); atmosphere.enabled=false -> zeros
    again = A.Atmosphere.for_run(to_plain(cfg), pup, wl, duration_s=0.05)
    np.testing.assert_array_equal(again.opd_m(0.02), atm.opd_m(0.02))
    off = A.Atmosphere.for_run(compose(["atmosphere.enabled=false"]), pup, wl)
    assert off.duration_s == 0.5 and not np.any(off.opd_m(0.3))


def test_bench_runs():
    # smoke test: the benchmark runs; its speed is measured by the benchmarks, not asserted
    ms = A.bench_atmosphere(n_px=16, n_frames=5, repeats=1)
    assert isinstance(ms, float)


def test_memory_guard():
    pup = make_pupil(16)
    with pytest.raises(MemoryError):
        A.Atmosphere(pup, _one_layer(30.0), 0.1, [500e-9], duration_s=5.0, max_screen_bytes=1e5)
    ok = A.Atmosphere(pup, _one_layer(30.0), 0.1, [500e-9], duration_s=0.5)
    assert ok.nbytes == 4 * int(np.prod(ok._fine_shape[0]))
