"""Tests of the PIAA-Nuller IFU (ristretto_grid.piaan), SPEC section 6 and 9.

Tolerances are stated next to each check with where the number comes from. Pupils of
64-96 px keep the file fast; the leak is converged to ~2e-6 absolute at 64 px (against
192 px), the couplings of order 0.5 to ~1e-4 relative.
"""

import hcipy
import numpy as np
import pytest

from ristretto_grid.config import RunConfig
from ristretto_grid.optics.pupil import make_circular_pupil, make_pupil
from ristretto_grid.piaan import PiaanIFU, bench_piaan, solve_design

LAMBDAS = np.array([620e-9, 675e-9, 730e-9, 785e-9, 840e-9])
BEST_BETA = 1.1209          # R / w at the Airy -> Gaussian optimum (Shaklan & Roddier 1988)


@pytest.fixture(scope="module")
def vlt96():
    return make_pupil(96)


@pytest.fixture(scope="module")
def ifu96(vlt96):
    return PiaanIFU(vlt96, wavelengths_m=LAMBDAS)


@pytest.fixture(scope="module")
def vlt64():
    return make_pupil(64)


@pytest.fixture(scope="module")
def ifu64(vlt64):
    return PiaanIFU(vlt64, wavelengths_m=LAMBDAS)


def _low_order_phase(pupil, lambdas, rms_nm=60.0):
    """A smooth static aberration (astigmatism + trefoil + tilt), same OPD at every wavelength."""
    x, y = np.asarray(pupil.grid.x), np.asarray(pupil.grid.y)
    r = np.hypot(x, y) / (0.5 * pupil.diameter_m)
    th = np.arctan2(y, x)
    opd = r ** 2 * np.cos(2 * th) + 0.7 * r ** 3 * np.sin(3 * th) + 0.3 * r * np.cos(th)
    m = pupil.transmission > 0.5
    opd *= rms_nm * 1e-9 / np.std(opd[m])
    return 2 * np.pi * opd[None, :] / np.asarray(lambdas)[:, None]


# ---------------------------------------------------------------------------- design
def test_design_nulls_are_exact_and_band_leak_small():
    d = solve_design(8.0, 1.116)
    # exact nulls of the continuous overlap at the requested separations
    assert np.all(d.star_leak_1d([1.8, 2.05, 2.35]) < 1e-20)
    # SPEC 6: intrinsic leak ~1e-5 across 620-840 nm (separations 2*730/840 .. 2*730/620)
    s = np.linspace(2 * 730 / 840, 2 * 730 / 620, 200)
    assert np.max(d.star_leak_1d(s)) < 1e-5
    # a lossless remapping needs A >= 0
    r = np.linspace(0, 4.0, 1001)
    assert np.min(d.amplitude(r)) > 0
    # the map sends the obstruction rim to the centre and the edge to the edge
    assert d.r_in_of_r_out(0.0) == pytest.approx(0.558)
    assert d.r_in_of_r_out(4.0) == pytest.approx(4.0)
    assert np.all(np.diff(d.r_in_of_r_out(r)) > 0)


def test_design_validation():
    with pytest.raises(ValueError):
        solve_design(8.0, 1.116, n_nulls=2, null_positions_lod=[1.8, 2.05, 2.35])
    with pytest.raises(ValueError):   # nulls this close to the core need a negative amplitude
        solve_design(8.0, 1.116, n_nulls=3, null_positions_lod=[0.8, 1.0, 1.2])


# ---------------------------------------------------------------------------- flat design
def test_flat_design_vlt_leak_and_planet(ifu96):
    rho_star, rho_planet = ifu96.flat_coupling()
    assert rho_star.shape == (7, 5) and rho_planet.shape == (7, 5)
    assert np.all(np.isnan(rho_planet[0]))
    leak = rho_star[1:].mean(axis=0)
    # SPEC 6: <= 3e-5 across the band with spiders (fiber-averaged, at every wavelength)
    assert np.all(leak <= 3e-5), leak
    assert np.all(leak > 1e-7)        # the spiders do leak: not an identically-zero null
    # SPEC 6: planet coupling 0.49-0.55 through the PIAA (brief: 0.45-0.6)
    assert np.all((rho_planet[1:] > 0.45) & (rho_planet[1:] < 0.6)), rho_planet
    # couple() of a zero phase (float32 weights) agrees with the float64 flat coupling
    s, p = ifu96.couple(np.zeros((5, 96 * 96)))
    np.testing.assert_allclose(s, rho_star, rtol=5e-3)
    np.testing.assert_allclose(p[1:], rho_planet[1:], rtol=1e-5)


def test_flat_design_without_spiders_matches_1d_hankel():
    """The 2D pipeline (remapping + back-remapped modes on pixels) reproduces the 1D design."""
    ifu = PiaanIFU(make_pupil(96, with_spiders=False), wavelengths_m=LAMBDAS)
    rho_star, _ = ifu.flat_coupling()
    ref = ifu.design.star_leak_1d(ifu.fiber_separation_at_lod)
    # leak: discretisation floor ~3e-7 absolute at 96 px (converges with sampling)
    np.testing.assert_allclose(rho_star[1:], np.broadcast_to(ref, (6, 5)), atol=5e-7)
    # central fiber: 1D value 0.6109 to 1e-3
    assert rho_star[0, 0] == pytest.approx(ifu.design.star_leak_1d(0.0)[0], rel=1e-3)


# ---------------------------------------------------------------------------- theory: 0.8145
def test_airy_into_gaussian_best_width():
    """SPEC 9: clear circular pupil into a centred Gaussian of best width couples 0.8145."""
    pupil = make_circular_pupil(96)
    eta = []
    for f in (0.95, 1.0, 1.05):
        ifu = PiaanIFU(pupil, wavelengths_m=[730e-9], apodize=False,
                       gaussian_width=f / BEST_BETA)
        eta.append(ifu.flat_coupling()[0][0, 0])
    assert eta[1] == pytest.approx(0.8145, abs=0.002)
    assert eta[1] > eta[0] and eta[1] > eta[2]   # it is the maximum over the width
    # and the analytic 2 (1 - exp(-b^2))^2 / b^2 at b = R/w = 1/(0.95/B) .. to 1e-4
    for f, e in zip((0.95, 1.05), (eta[0], eta[2])):
        b = BEST_BETA / f
        assert e == pytest.approx(2 * (1 - np.exp(-b * b)) ** 2 / (b * b), abs=1e-4)


# ---------------------------------------------------------------------------- hcipy cross-check
def _hcipy_coupling(e_pupil, pupil_grid, wavelength, ifu, energy):
    """Focal-plane overlap with hcipy's Fraunhofer propagator and Gaussian fiber modes.

    hcipy traps: SingleModeFiberArray returns conj(<E, M>) (magnitude is what matters) and
    its mode is normalised with the focal-grid weights, so |amplitude|^2 is the coupled power
    in the units of sum |E|^2 * weights; we divide by the pupil energy (Parseval).
    """
    d = ifu.diameter_m
    focal = hcipy.make_focal_grid(q=4, num_airy=7, spatial_resolution=wavelength / d)
    prop = hcipy.FraunhoferPropagator(pupil_grid, focal, focal_length=1.0)
    wf = hcipy.Wavefront(hcipy.Field(e_pupil, pupil_grid), wavelength)
    foc = prop(wf)
    s = ifu.fiber_separation_lod * ifu.lambda0_m / d          # fiber offset [rad] (fixed on sky)
    ang = np.radians(ifu.fiber_angles_deg[1:])
    fx = np.concatenate([[0.0], s * np.cos(ang)])
    fy = np.concatenate([[0.0], s * np.sin(ang)])
    fibers = hcipy.CartesianGrid(hcipy.UnstructuredCoords([fx, fy]))
    mfd = 2 * wavelength / (np.pi * ifu.design.mode_width_m)   # focal waist w_f = lambda f / (pi w)
    smf = hcipy.SingleModeFiberArray(focal, fibers, hcipy.make_gaussian_fiber_mode(mfd))
    amp = smf.forward(foc).electric_field
    return np.abs(np.asarray(amp)) ** 2 / energy


def test_pupil_plane_coupling_equals_hcipy_focal_plane_no_piaa(vlt64):
    """Fast path (input-plane weights) vs hcipy on the plain VLT pupil, aberrated wavefront.

    ``supersampling=1`` samples the aperture and the modes at the pixel centres, the same
    discrete field hcipy propagates, so this checks the conventions (tilt sign, fiber
    positions, mode width <-> MFD, normalisation) at 1e-3. With the default sub-pixel
    integrals the two differ by the discretisation (~4e-4 on the central fiber at 64 px).
    """
    ifu = PiaanIFU(vlt64, wavelengths_m=[620e-9, 840e-9], apodize=False, gaussian_width=0.9,
                   supersampling=1)
    phase = _low_order_phase(vlt64, ifu.wavelengths_m, rms_nm=40.0)
    rho_star, _ = ifu.couple(phase)
    t_centre = np.asarray(ifu._evaluate_aperture(np.asarray(vlt64.grid.x), np.asarray(vlt64.grid.y)))
    for iw, lam in enumerate(ifu.wavelengths_m):
        e = t_centre * np.exp(1j * phase[iw])
        ref = _hcipy_coupling(e, vlt64.grid, lam, ifu, energy=ifu.input_flux_m2)
        np.testing.assert_allclose(rho_star[:, iw], ref, rtol=1e-3)
        assert np.all(ref[1:] > 1e-4)      # a real leak, not a compare of two zeros


def test_output_plane_coupling_equals_hcipy_focal_plane(ifu64, vlt64):
    """couple_field on the PIAA output field vs hcipy, star (aberrated) and planet fields."""
    phase = _low_order_phase(vlt64, LAMBDAS, rms_nm=40.0)
    e_out = ifu64.output_field(phase)
    rho_star, _ = ifu64.couple_field(e_out)
    grid = ifu64.output_grid
    dA = float(grid.weights[0]) if np.ndim(grid.weights) else float(grid.weights)
    x, y = np.asarray(vlt64.grid.x), np.asarray(vlt64.grid.y)
    for iw in (0, 2, 4):
        lam = LAMBDAS[iw]
        energy = np.sum(np.abs(e_out[iw]) ** 2) * dA
        ref = _hcipy_coupling(e_out[iw], grid, lam, ifu64, energy=energy)
        np.testing.assert_allclose(rho_star[:, iw], ref, rtol=1e-3)   # leaks here ~1e-5..1e-4
        # planet on fiber 2 (60 deg): its tilted field through the PIAA into fiber 2
        k = 2
        u = np.radians(ifu64.fiber_angles_deg[k])
        tilt = 2 * np.pi * ifu64.planet_separation_at_lod[iw] * (x * np.cos(u) + y * np.sin(u)) / 8.0
        ph_p = phase.copy()
        ph_p[iw] += tilt
        e_p = ifu64.output_field(ph_p)[iw]
        ref_p = _hcipy_coupling(e_p, grid, lam, ifu64, energy=np.sum(np.abs(e_p) ** 2) * dA)[k]
        e_all = e_out.copy()
        e_all[iw] = e_p
        got = ifu64.couple_field(e_all)[0][k, iw]
        assert got == pytest.approx(ref_p, rel=1e-3)
        assert 0.45 < got < 0.6


# ---------------------------------------------------------------------------- consistency
def test_fast_path_matches_output_plane_path(ifu64, vlt64):
    """couple (input-plane weights) vs couple_field(output_field) (remapped field)."""
    phase = _low_order_phase(vlt64, LAMBDAS, rms_nm=60.0)
    s_in, p_in = ifu64.couple(phase)
    s_out, p_out = ifu64.couple_field(ifu64.output_field(phase), energy_m2=ifu64.output_flux_m2)
    # two discretisations of the same integral at 64 px: couplings ~0.5 agree to
    # 5e-3, leaks (here 4e-5..4e-3) to 3 % plus the ~2e-6 absolute discretisation floor
    np.testing.assert_allclose(s_out[0], s_in[0], rtol=5e-3)
    np.testing.assert_allclose(p_out[1:], p_in[1:], rtol=5e-3)
    np.testing.assert_allclose(s_out[1:], s_in[1:], rtol=3e-2, atol=5e-6)
    assert s_in[1:].mean() > 3 * ifu64.flat_coupling()[0][1:].mean()   # the aberration does leak


def test_remapping_conserves_energy(ifu64):
    """Output intensity c A^2 T(x_in)^2 integrates to the input flux (exact pixel integrals)."""
    # input flux: the VLT UT3 area pi (R^2 - r_obs^2) minus 4 spiders ~0.58 m^2
    assert ifu64.input_flux_m2 == pytest.approx(np.pi * (16 - 0.558 ** 2) - 0.58, rel=2e-3)
    # remapping: within 1e-3 (lattice sampling of the bright output edge, c A(R)^2 ~ 5.4)
    assert ifu64.output_flux_m2 == pytest.approx(ifu64.input_flux_m2, rel=1e-3)
    # the 1D design: int c A^2 2 pi r dr = pi (R^2 - r_obs^2) (trapezoid table)
    d = ifu64.design
    r = np.linspace(0, 4.0, 200001)
    f = d.output_intensity(r) * 2 * np.pi * r
    assert np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(r)) == pytest.approx(np.pi * (16 - 0.558 ** 2), rel=1e-6)


def test_tip_tilt_raises_leak(ifu96, vlt96):
    """A 0.05 lambda0/D star offset raises the mean outer leak into 1e-5..1e-4 (brief)."""
    x = np.asarray(vlt96.grid.x)
    phase = 2 * np.pi * 0.05 * (730e-9 / LAMBDAS)[:, None] * x[None, :] / 8.0
    flat = ifu96.flat_coupling()[0][1:].mean()
    tilted = ifu96.couple(phase)[0][1:].mean()
    assert 1e-5 < tilted < 1e-4
    assert tilted > flat
    # a bigger offset leaks more (quadratic growth away from the null)
    tilted2 = ifu96.couple(4 * phase)[0][1:].mean()
    assert tilted2 > 3 * tilted


def test_batch_equals_per_frame(ifu64):
    rng = np.random.default_rng(3)
    phases = 0.2 * rng.standard_normal((40, 5, 64 * 64))     # > one internal chunk (32)
    bs, bp = ifu64.couple(phases)
    assert bs.shape == (40, 7, 5) and bp.shape == (40, 7, 5)
    for i in (0, 1, 31, 32, 39):
        s, p = ifu64.couple(phases[i])
        # float32 sums in a different order (gemm vs gemv): ~1e-10 absolute
        np.testing.assert_allclose(bs[i], s, rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose(bp[i], p, rtol=1e-5, atol=1e-9)
    # float32 input goes through the same path
    s32, _ = ifu64.couple(phases[0].astype(np.float32))
    np.testing.assert_allclose(s32, bs[0], rtol=1e-4, atol=1e-10)


def test_phase_outside_pupil_is_ignored(ifu64, vlt64):
    rng = np.random.default_rng(4)
    phase = np.zeros((5, 64 * 64))
    phase[:, vlt64.transmission == 0] = rng.standard_normal((5, int(np.sum(vlt64.transmission == 0))))
    s, _ = ifu64.couple(phase)
    np.testing.assert_allclose(s, ifu64.flat_coupling()[0], rtol=5e-3)


def test_planet_separation_and_config():
    pupil = make_pupil(48)
    ref = PiaanIFU(pupil, wavelengths_m=LAMBDAS)
    cfg = RunConfig()
    a = PiaanIFU.from_config(cfg.piaan, pupil)                              # the piaan block
    np.testing.assert_allclose(a.flat_coupling()[1][1:], ref.flat_coupling()[1][1:], rtol=1e-12)
    np.testing.assert_allclose(a.flat_coupling()[0], ref.flat_coupling()[0], rtol=1e-12)
    np.testing.assert_allclose(a.fiber_angles_deg[1:], 60.0 * np.arange(6))
    # planet at the fiber separation = default; off the fiber it couples less
    c = PiaanIFU(pupil, wavelengths_m=LAMBDAS, planet_separation_lod=2.0)
    np.testing.assert_allclose(c.flat_coupling()[1][1:], ref.flat_coupling()[1][1:], rtol=1e-12)
    e = PiaanIFU(pupil, wavelengths_m=LAMBDAS, planet_separation_lod=2.4)
    assert np.all(e.flat_coupling()[1][1:] < ref.flat_coupling()[1][1:])


def test_bench_runs():
    # smoke test: the benchmark runs; its speed is measured by the benchmarks, not asserted
    ms = bench_piaan(48, repeats=5)
    assert isinstance(ms, float)


def test_long_exposure_structure_function_equals_quadrature_of_frames(ifu64, vlt64):
    """couple_long_exposure (mutual coherence via FFT) = average of couple over a Gaussian
    tip-tilt jitter computed by Gauss-Hermite quadrature (exact for the expectation up to
    float32 rounding), here along x only so that the lag orientation is tested too."""
    sig = 0.08 * 730e-9 / 8.0                       # jitter rms [rad on sky] along x
    le_s, le_p = ifu64.couple_long_exposure(
        lambda dx, dy, lam: (2 * np.pi * sig / lam) ** 2 * dx ** 2)
    nodes, weights = np.polynomial.hermite_e.hermegauss(16)
    weights = weights / weights.sum()
    x = np.asarray(vlt64.grid.x)
    phases = 2 * np.pi * sig * nodes[:, None, None] * x[None, None, :] / LAMBDAS[None, :, None]
    bs, bp = ifu64.couple(phases)
    qs, qp = np.tensordot(weights, bs, 1), np.tensordot(weights, bp, 1)
    np.testing.assert_allclose(le_s, qs, rtol=1e-4, atol=1e-10)
    np.testing.assert_allclose(le_p[1:], qp[1:], rtol=1e-4)
    assert le_s[1:].mean() > 2 * ifu64.flat_coupling()[0][1:].mean()   # the jitter leaks
    # a zero structure function is the flat wavefront
    z_s, z_p = ifu64.couple_long_exposure(np.zeros((5, 127, 127)))
    np.testing.assert_allclose(z_s, ifu64.flat_coupling()[0], rtol=1e-4, atol=1e-10)


def test_per_frame_kernel_matches_complex128_overlaps(ifu64):
    """The per-frame compact kernel (row 0 real, opposite fibers conjugate, float64 sums) gives
    the couplings of the full 13-row float32 weights summed in complex128, here bounded at 1e-5 on every
    star (1e-6 .. 0.55) and planet coupling."""
    rng = np.random.default_rng(11)
    phase = (0.3 * rng.standard_normal((len(LAMBDAS), 64 * 64))).astype(np.float32)
    s, p = ifu64.couple(phase)
    z = np.exp(1j * phase[:, ifu64.illuminated_indices].astype(np.float64))
    y = np.einsum("wmj,wj->wm", ifu64.overlap_weights().astype(np.complex128), z)
    s_ref, p_ref = ifu64._to_rho(np.abs(y) ** 2 * ifu64.coupling_norm)
    assert s.min() < 1e-4 < 0.1 < s.max()          # both nulled and bright fibers are checked
    np.testing.assert_allclose(s, s_ref, rtol=1e-5, atol=0)
    np.testing.assert_allclose(p[1:], p_ref[1:], rtol=1e-5, atol=0)
    assert np.all(np.isnan(p[0]))
    # the weights' structure the kernel relies on
    c = ifu64.overlap_weights()
    np.testing.assert_array_equal(c[:, [4, 5, 6, 10, 11, 12]], np.conj(c[:, [1, 2, 3, 7, 8, 9]]))
    assert not np.any(c[:, 0].imag)
