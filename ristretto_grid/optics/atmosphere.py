"""Atmospheric turbulence: Cn2 profiles, conditions, frozen-flow von Karman layers and their
per-wavelength sampling with the chromatic pupil shift (SPEC section 1).

Physical content and conventions
--------------------------------
* Profiles (:func:`layer_profile`): heights [m above the site, vertical], Cn2 fractions
  (normalised to sum 1), wind speeds [m/s] and directions [deg].  A direction is where
  the turbulence pattern moves to, counter-clockwise from the pupil +x axis: the OPD seen
  at pupil point x at time t is S(x - v t).  Layers without winds (the 9-layer profile)
  take the speed of the 10-layer Paranal profile linearly interpolated in height, and the
  direction of the linearly interpolated wind *vector* (interpolating the angle itself is
  ambiguous between -90 and +90 deg; the vector has no wrap-around), clamped beyond the
  lowest/highest 10-layer heights.
* Conditions: r0 = 0.976 * 500 nm / seeing at 500 nm and zenith (:func:`r0_m`),
  r0 ~ lambda^(6/5), at airmass X: r0 X^(-3/5), layer distance h X, winds unchanged.
  The condition's wind is the 5/3-moment v_eff = (sum w v^(5/3))^(3/5); every layer
  speed is scaled by v_target / v_eff (:func:`scale_winds`).  tau0 = 0.314 r0 / v_eff.
* Screens: von Karman phase with outer scale L0, PSD 0.022896 r0^(-5/3) (f^2 + L0^-2)^(-11/6)
  (f in cycles/m).  Each layer is ONE screen generated at construction, long enough for
  the whole run (never wrapped, never repeated): an FFT screen on a box larger than the
  needed strip by a guard of L0 in both directions (no periodic image of the strip within
  L0 of itself), plus 3 levels of Lane/Johansson-Gavel subharmonics for the frequencies
  below the box fundamental.  Screen values are OPD in metres (achromatic; the phase at
  wavelength lambda is 2 pi OPD / lambda), r0 defined at 500 nm.
* Sub-pixel translation: screens are synthesised on a grid ``oversampling`` (default 4)
  times finer than the pupil and sampled with bilinear weights.  Exact ensemble structure
  function of generator + sampler (from the generator's spectral weights, 120 px pupil,
  L0 = 20 m; tests/test_atmosphere.py), error vs von Karman at 2 / 4 / 8 px:
    x4 + bilinear, worst offset (1/8, 1/8) px:      -2.6 / -1.0 / -0.4 %
    x3 + bilinear, worst offset (1/6, 1/6) px:      -4.0 / -1.6 / -0.6 %
    x2 + bilinear, worst offset (1/4, 1/4) px:      -7.1 / -2.9 / -1.1 %
    pupil-sampled + bilinear, offset (1/2, 1/2):   -17.6 / -7.9 / -3.3 %
    pupil-sampled + Keys cubic, (1/2, 1/2):         -8.4 / -2.9 / -1.1 %  (prototype)
    Fourier x2 upsampling + bilinear, worst:        -7.5 / -3.1 / -1.3 %  (prototype)
  Only x3 and x4 stay within 5 % at 2 px for every offset; x4 leaves margin at the same
  per-frame cost (4 taps).  ``subpixel="bilinear"`` selects the plain bilinear on a
  pupil-sampled screen (oversampling 1), for comparison (memory and time per frame:
  :func:`bench_atmosphere`, docs/findings/loop-config.md).
* Chromatic pupil shift: each wavelength samples every layer at its own footprint,
  offset by ``dar_shift_m(h, lambda, lambda_ref, z)`` (refraction.py) along the
  parallactic direction (unit vector (cos q, sin q) in pupil x, y: towards the zenith),
  relative to the reference wavelength (default 1600 nm, the R-WFS beam, whose footprint
  is centred on the pupil).  Bluer wavelengths are displaced towards +u.
* Per frame, :meth:`Atmosphere.opd_m` sums all layers into all wavelengths in one numba
  pass (one core) with precomputed per-layer/per-wavelength offsets; float32 OPD.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Optional, Sequence

import numba
import numpy as np
import scipy.fft
from scipy.special import gamma, kv

from ristretto_grid.config import (SCIENCE_WAVELENGTHS_M, AtmosphereConfig, ConditionConfig, ConfigLike,
                                   WindProfileConfig, as_structured, compose)
from ristretto_grid.config import duration_s as run_duration_s
from ristretto_grid.optics import refraction
from ristretto_grid.optics.pupil import Pupil, make_pupil

ARCSEC_RAD = np.pi / 180.0 / 3600.0
#: Wavelength at which seeing and r0 are defined [m].
R0_WAVELENGTH_M = 500e-9
#: Coefficient of the Kolmogorov phase PSD in cycles/m: Phi = C r0^(-5/3) f^(-11/3),
#: C = (24/5 Gamma(6/5))^(5/6) Gamma(11/6)^2 / (2 pi^(11/3)) = 0.0228956.
PSD_COEFFICIENT = 0.02289558710855519


# --------------------------------------------------------------------------- profiles
@dataclass(frozen=True)
class LayerProfile:
    """Turbulent layers: heights [m, vertical above the site], Cn2 fractions (sum 1),
    speeds [m/s], directions [deg, where the pattern moves, CCW from pupil +x]."""

    heights_m: np.ndarray
    fractions: np.ndarray
    speeds_mps: np.ndarray
    directions_deg: np.ndarray

    @property
    def n_layers(self) -> int:
        return int(self.heights_m.size)

    @property
    def v_eff_mps(self) -> float:
        """5/3-moment effective wind speed [m/s]."""
        return effective_wind_mps(self.fractions, self.speeds_mps)

    @property
    def velocities_mps(self) -> np.ndarray:
        """Wind vectors (n_layers, 2) = (vx, vy) [m/s] in pupil coordinates."""
        a = np.deg2rad(self.directions_deg)
        return np.stack([self.speeds_mps * np.cos(a), self.speeds_mps * np.sin(a)], axis=1)


def _interp_winds(heights_m, reference: WindProfileConfig):
    """Speed and direction of the reference profile's winds at ``heights_m`` (module doc).

    ``reference``: an object with ``heights_m``, ``speeds_mps``, ``directions_deg``
    (:class:`ristretto_grid.config.WindProfileConfig`; the 10-layer Paranal profile for paranal9).
    """
    h10 = np.asarray(reference.heights_m, dtype=float)
    s10 = np.asarray(reference.speeds_mps, dtype=float)
    a10 = np.deg2rad(np.asarray(reference.directions_deg, dtype=float))
    h = np.asarray(heights_m, dtype=float)
    speed = np.interp(h, h10, s10)
    vx = np.interp(h, h10, s10 * np.cos(a10))
    vy = np.interp(h, h10, s10 * np.sin(a10))
    direction = np.rad2deg(np.arctan2(vy, vx))
    # exactly opposite neighbours at equal weight leave no direction: take the nearest layer's
    nearest = np.rad2deg(a10[np.argmin(np.abs(h[:, None] - h10[None, :]), axis=1)])
    weak = np.hypot(vx, vy) < 1e-6 * np.maximum(speed, 1e-12)
    direction = np.where(weak, nearest, direction)
    return speed, direction


def layer_profile(atm: AtmosphereConfig) -> LayerProfile:
    """The layers of an :class:`ristretto_grid.config.AtmosphereConfig`.

    Fractions are normalised to sum 1.  ``speeds_mps``/``directions_deg`` null: the winds of
    ``atm.wind_reference`` interpolated at each height (module docstring).  Speeds are the
    profile's own; scale them with :func:`scale_winds`.
    """
    h = np.asarray(atm.heights_m, dtype=float)
    w = np.asarray(atm.fractions, dtype=float)
    if h.ndim != 1 or w.shape != h.shape:
        raise ValueError(f"heights_m and fractions must be 1-D of the same length, got {h.shape}, {w.shape}")
    if np.any(w < 0) or w.sum() <= 0:
        raise ValueError("fractions must be >= 0 with a positive sum")
    if np.any(h < 0):
        raise ValueError("heights_m must be >= 0 (above the site)")
    speeds, dirs = atm.speeds_mps, atm.directions_deg
    if speeds is None or dirs is None:
        if atm.wind_reference is None:
            raise ValueError("speeds_mps/directions_deg null need a wind_reference profile")
        s_i, d_i = _interp_winds(h, atm.wind_reference)
    s = s_i if speeds is None else np.asarray(speeds, dtype=float)
    d = d_i if dirs is None else np.asarray(dirs, dtype=float)
    if s.shape != h.shape or d.shape != h.shape:
        raise ValueError("speeds_mps and directions_deg need one value per height (or null)")
    return LayerProfile(heights_m=h, fractions=w / w.sum(), speeds_mps=s, directions_deg=d)


def effective_wind_mps(fractions, speeds) -> float:
    """v_eff = (sum w v^(5/3))^(3/5) [m/s] with w the Cn2 fractions (normalised here)."""
    w = np.asarray(fractions, dtype=float)
    v = np.abs(np.asarray(speeds, dtype=float))
    return float((np.sum(w * v ** (5.0 / 3.0)) / np.sum(w)) ** 0.6)


def scale_winds(profile: LayerProfile, wind_mps: float) -> LayerProfile:
    """Every layer speed multiplied by wind_mps / v_eff (directions unchanged)."""
    veff = profile.v_eff_mps
    if wind_mps < 0:
        raise ValueError("wind_mps must be >= 0")
    factor = 0.0 if veff == 0 else wind_mps / veff
    return LayerProfile(profile.heights_m, profile.fractions, profile.speeds_mps * factor,
                        profile.directions_deg)


def condition_profile(atmosphere: AtmosphereConfig, condition: ConditionConfig) -> LayerProfile:
    """The layers of ``atmosphere`` under ``condition``: winds scaled to ``condition.wind_mps``
    (:func:`scale_winds`), then the lowest layer at ``condition.ground_wind_mps`` when it is set
    (a low ground wind under otherwise ordinary winds: where the low-wind effect occurs)."""
    prof = scale_winds(layer_profile(atmosphere), float(condition.wind_mps))
    if condition.ground_wind_mps is None:
        return prof
    speeds = np.array(prof.speeds_mps, dtype=float)
    speeds[int(np.argmin(prof.heights_m))] = float(condition.ground_wind_mps)
    return LayerProfile(prof.heights_m, prof.fractions, speeds, prof.directions_deg)


def r0_m(seeing_arcsec: float, wavelength_m: float = R0_WAVELENGTH_M, airmass: float = 1.0) -> float:
    """Fried parameter [m]: 0.976 * 500 nm / seeing (at 500 nm, zenith) x (lambda/500 nm)^(6/5) x X^(-3/5)."""
    if seeing_arcsec <= 0:
        raise ValueError("seeing_arcsec must be > 0")
    if airmass < 1.0:
        raise ValueError("airmass must be >= 1")
    r0 = 0.976 * R0_WAVELENGTH_M / (seeing_arcsec * ARCSEC_RAD)
    return float(r0 * (wavelength_m / R0_WAVELENGTH_M) ** 1.2 * airmass ** -0.6)


def tau0_s(r0: float, v_eff: float) -> float:
    """Coherence time tau0 = 0.314 r0 / v_eff [s] (r0 at the wavelength of interest)."""
    return float(np.inf) if v_eff == 0 else float(0.314 * r0 / v_eff)


# --------------------------------------------------------------------------- von Karman theory
def von_karman_psd(f_cyc_per_m, r0: float, outer_scale_m: float):
    """Phase PSD [rad^2 m^2] at spatial frequency f [cycles/m] (r0 and phase at one wavelength)."""
    f2 = np.asarray(f_cyc_per_m, dtype=float) ** 2
    return PSD_COEFFICIENT * r0 ** (-5.0 / 3.0) * (f2 + outer_scale_m ** -2) ** (-11.0 / 6.0)


def von_karman_structure_function(r_m, r0: float, outer_scale_m: float):
    """Von Karman phase structure function D(r) [rad^2] (-> 6.88 (r/r0)^(5/3) for r << L0).

    D(r) = (L0/r0)^(5/3) 2^(1/6) Gamma(11/6) / pi^(8/3) (24/5 Gamma(6/5))^(5/6)
           [Gamma(5/6) / 2^(1/6) - x^(5/6) K_{5/6}(x)],  x = 2 pi r / L0
    (e.g. Conan 2000; hcipy.phase_structure_function_von_karman).
    """
    r = np.maximum(np.asarray(r_m, dtype=float), 1e-12)
    x = 2 * np.pi * r / outer_scale_m
    pref = (outer_scale_m / r0) ** (5 / 3) * 2 ** (1 / 6) * gamma(11 / 6) / np.pi ** (8 / 3) \
        * (24 / 5 * gamma(6 / 5)) ** (5 / 6)
    return pref * (gamma(5 / 6) / 2 ** (1 / 6) - x ** (5 / 6) * kv(5 / 6, x))


def von_karman_variance(r0: float, outer_scale_m: float) -> float:
    """Phase variance of von Karman turbulence [rad^2]: 0.0863 (L0/r0)^(5/3) (= D(inf)/2)."""
    return float(0.5 * (outer_scale_m / r0) ** (5 / 3) * 2 ** (1 / 6) * gamma(11 / 6) / np.pi ** (8 / 3)
                 * (24 / 5 * gamma(6 / 5)) ** (5 / 6) * gamma(5 / 6) / 2 ** (1 / 6))


# --------------------------------------------------------------------------- screen synthesis
N_SUBHARMONICS = 3


def _subharmonic_frequencies(ny: int, nx: int, pixel_m: float, n_sub: int = N_SUBHARMONICS):
    """(level, fx, fy, cell area) of the subharmonic points of a (ny, nx) box: at level p the
    central FFT cell is divided into 3 x 3 cells of (dfx, dfy)/3^p, the outer 8 are kept."""
    dfx, dfy = 1.0 / (nx * pixel_m), 1.0 / (ny * pixel_m)
    out = []
    for p in range(1, n_sub + 1):
        ax, ay = dfx / 3 ** p, dfy / 3 ** p
        for j in (-1, 0, 1):
            for i in (-1, 0, 1):
                if i or j:
                    out.append((p, i * ax, j * ay, ax * ay))
    return out


def _generator_weights(ny: int, nx: int, pixel_m: float, outer_scale_m: float,
                       n_sub: int = N_SUBHARMONICS):
    """Frequencies and variance weights (fx, fy, w) of every term of the screen generator for
    r0 = 1 m: the ensemble covariance of the screen is sum w cos(2 pi f.r).  Used by tests to
    compute the exact ensemble structure function of the generator + interpolator."""
    fx = np.fft.fftfreq(nx, pixel_m)
    fy = np.fft.fftfreq(ny, pixel_m)
    FX, FY = np.meshgrid(fx, fy)
    w = von_karman_psd(np.hypot(FX, FY), 1.0, outer_scale_m) / (nx * pixel_m * ny * pixel_m)
    w[0, 0] = 0.0
    sub = _subharmonic_frequencies(ny, nx, pixel_m, n_sub)
    sfx = np.array([s[1] for s in sub])
    sfy = np.array([s[2] for s in sub])
    sw = von_karman_psd(np.hypot(sfx, sfy), 1.0, outer_scale_m) * np.array([s[3] for s in sub])
    return (np.concatenate([FX.ravel(), sfx]), np.concatenate([FY.ravel(), sfy]),
            np.concatenate([w.ravel(), sw]))


@numba.njit(cache=True, fastmath=True, nogil=True)
def _shape_spectrum(spec, fy, fx, inv_l0_2, scale, even_nx):  # pragma: no cover (jit)
    """spec[i, j] *= sqrt(scale (fx^2 + fy^2 + L0^-2)^(-11/6)); piston zeroed; the
    self-conjugate columns (fx = 0 and the Nyquist column of an even nx) x sqrt(2),
    because irfft keeps only their real part."""
    ny, nxh = spec.shape
    for i in range(ny):
        fy2 = fy[i] * fy[i] + inv_l0_2
        for j in range(nxh):
            a = np.sqrt(scale * (fx[j] * fx[j] + fy2) ** (-11.0 / 6.0))
            if j == 0 or (even_nx and j == nxh - 1):
                a *= np.sqrt(2.0)
            spec[i, j] *= np.float32(a)
    spec[0, 0] = 0.0


def _von_karman_screen(box: tuple, crop: tuple, pixel_m: float, outer_scale_m: float,
                       rng: np.random.Generator, n_sub: int = N_SUBHARMONICS) -> np.ndarray:
    """Von Karman phase [rad] for r0 = 1 m, float32 array of shape ``crop``.

    A periodic FFT screen on the ``box`` = (ny, nx) grid (real transform of a half-plane
    Hermitian spectrum: every frequency of the full plane has variance weight
    PSD * dfx * dfy) cropped to ``crop``, plus subharmonics of the box evaluated on the crop.
    """
    ny, nx = box
    cy, cx = crop
    if cy > ny or cx > nx:
        raise ValueError("crop larger than the generation box")
    dfx, dfy = 1.0 / (nx * pixel_m), 1.0 / (ny * pixel_m)
    spec = rng.standard_normal((ny, nx // 2 + 1, 2), dtype=np.float32).view(np.complex64)[..., 0]
    # amplitude sqrt(PSD dfx dfy / 2); E|c|^2 = PSD dfx dfy on every half-plane entry
    _shape_spectrum(spec, np.fft.fftfreq(ny, pixel_m), np.fft.rfftfreq(nx, pixel_m),
                    outer_scale_m ** -2, PSD_COEFFICIENT * dfx * dfy / 2.0, nx % 2 == 0)
    full = scipy.fft.irfft2(spec, s=(ny, nx), norm="forward", workers=1)
    del spec
    screen = np.array(full[:cy, :cx], dtype=np.float32, order="C")
    del full
    # subharmonics: sum over points of Re(c exp(2 pi i (fx x + fy y))), E|c|^2 = 2 w; low rank
    sub = _subharmonic_frequencies(ny, nx, pixel_m, n_sub)
    if sub:
        f_x = np.array([s[1] for s in sub])
        f_y = np.array([s[2] for s in sub])
        w = von_karman_psd(np.hypot(f_x, f_y), 1.0, outer_scale_m) * np.array([s[3] for s in sub])
        c = (rng.standard_normal(len(sub)) + 1j * rng.standard_normal(len(sub))) * np.sqrt(w)
        y = np.arange(cy) * pixel_m
        x = np.arange(cx) * pixel_m
        a = np.exp(2j * np.pi * np.outer(y, f_y)) * c[None, :]      # (cy, n)
        b = np.exp(2j * np.pi * np.outer(f_x, x))                   # (n, cx)
        left = np.concatenate([a.real, -a.imag], axis=1).astype(np.float32)
        right = np.concatenate([b.real, b.imag], axis=0).astype(np.float32)
        for r0_ in range(0, cy, 2048):
            screen[r0_:r0_ + 2048] += left[r0_:r0_ + 2048] @ right
    return screen


# --------------------------------------------------------------------------- per-frame kernel
@numba.njit(cache=True, fastmath=True, nogil=True)
def _accumulate_layers(data, bases, plane_ny, plane_nx, k, offsets, n, out):  # pragma: no cover (jit)
    """out[w, i*n + j] = sum_l bilinear(screen_l, fine position (k i + oy_lw, k j + ox_lw)).

    Screens are stored as k*k polyphase planes P[a, b, m, q] = F[k m + a, k q + b] flattened
    in ``data`` from ``bases[l]``, each plane (plane_ny[l], plane_nx[l]): the four bilinear
    taps of a pupil row are four contiguous rows of planes.  Layers outer, wavelengths inner
    (a layer's window stays in cache for all wavelengths; docs/findings/loop-config.md).
    """
    n_layers = offsets.shape[0]
    n_wl = offsets.shape[1]
    out[:, :] = 0.0
    one = np.float32(1.0)
    for l in range(n_layers):
        pnx = plane_nx[l]
        plane = plane_ny[l] * pnx
        for w in range(n_wl):
            o = out[w]
            oy = offsets[l, w, 0]
            ox = offsets[l, w, 1]
            iy = int(np.floor(oy))
            ix = int(np.floor(ox))
            fy = np.float32(oy - iy)
            fx = np.float32(ox - ix)
            qy = iy // k
            ry = iy - qy * k
            qx = ix // k
            rx = ix - qx * k
            ry2 = ry + 1
            qy2 = qy
            if ry2 == k:
                ry2 = 0
                qy2 = qy + 1
            rx2 = rx + 1
            qx2 = qx
            if rx2 == k:
                rx2 = 0
                qx2 = qx + 1
            w00 = (one - fy) * (one - fx)
            w01 = (one - fy) * fx
            w10 = fy * (one - fx)
            w11 = fy * fx
            b00 = bases[l] + (ry * k + rx) * plane + qy * pnx + qx
            b01 = bases[l] + (ry * k + rx2) * plane + qy * pnx + qx2
            b10 = bases[l] + (ry2 * k + rx) * plane + qy2 * pnx + qx
            b11 = bases[l] + (ry2 * k + rx2) * plane + qy2 * pnx + qx2
            for i in range(n):
                r = i * pnx
                s00 = data[b00 + r:b00 + r + n]
                s01 = data[b01 + r:b01 + r + n]
                s10 = data[b10 + r:b10 + r + n]
                s11 = data[b11 + r:b11 + r + n]
                oo = o[i * n:(i + 1) * n]
                for j in range(n):
                    oo[j] += w00 * s00[j] + w01 * s01[j] + w10 * s10[j] + w11 * s11[j]


# --------------------------------------------------------------------------- the atmosphere
def _layer_rngs(seed, n: int):
    if isinstance(seed, np.random.Generator):
        return seed.spawn(n)
    ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    return [np.random.default_rng(s) for s in ss.spawn(n)]


class Atmosphere:
    """Frozen-flow von Karman layers sampled at each wavelength with its DAR footprint.

    Parameters
    ----------
    pupil : Pupil
        Sampling of the pupil plane (``n_px`` across ``diameter_m``).
    layers : LayerProfile
        Layers with their final (already scaled) speeds; heights vertical above the site.
    r0_zenith_m : float
        Total Fried parameter at 500 nm at zenith [m]; each layer has r0 w^(-3/5) X^(-3/5).
    wavelengths_m : sequence of float
        Wavelengths [m] sampled by :meth:`opd_m` (row order of its output).
    duration_s : float
        Run duration [s]: screens cover t in [0, duration_s] without repetition.
    airmass : float
        X = sec z; zenith angle of the DAR; layer distances h X.
    outer_scale_m : float
        Von Karman outer scale L0 [m].
    seed : int, SeedSequence or Generator
        Randomness; layer l uses the l-th spawned child stream.
    reference_wavelength_m : float
        Wavelength whose footprint is centred on the pupil (default 1600 nm, the R-WFS).
    parallactic_angle_rad : float
        Direction (CCW from pupil +x) of the zenith in the pupil: bluer footprints move along it.
    chromatic_shift : bool
        False: every wavelength sees the reference footprint.
    site : refraction.Site
        Conditions for the refractive index.
    density_weighted : bool
        H_eff(h) = int rho/rho0 (True) or h.
    subpixel : {"oversampled", "bilinear"}
        Oversampled screens + bilinear (default), or bilinear on pupil-sampled screens.
        "fourier" (the config's historical name) is accepted as "oversampled".
    oversampling : int
        Screen grid refinement for "oversampled" (default 4).
    enabled : bool
        False: no screens, zero OPD.
    index_chromatism : bool
        True: row w is the OPD times ``(n(lambda_w) - 1) / (n(lambda_ref) - 1)`` (Ciddor at ``site``,
        ``lambda_ref`` the reference wavelength, the R-WFS's): the sensor sees the achromatic model's
        OPD and every other wavelength its refractivity ratio to it (the 2 % between 500 nm, where
        the seeing is defined, and 1600 nm is left out, so the switch removes only the differential
        chromatism between sensing and science); False: the same OPD at every wavelength.
    max_screen_bytes : float
        Refuse (MemoryError) to build screens larger than this (long runs at fine sampling).
    """

    def __init__(self, pupil: Pupil, layers: LayerProfile, r0_zenith_m: float, wavelengths_m: Sequence[float],
                 duration_s: float, *, airmass: float = 1.0, outer_scale_m: float = 20.0, seed: Any = 1,
                 reference_wavelength_m: float = 1600e-9, parallactic_angle_rad: float = 0.0,
                 chromatic_shift: bool = True, site: refraction.Site = refraction.PARANAL,
                 density_weighted: bool = True, subpixel: str = "oversampled", oversampling: int = 4,
                 enabled: bool = True, max_screen_bytes: float = 4e9, index_chromatism: bool = False):
        if duration_s <= 0:
            raise ValueError("duration_s must be > 0")
        if airmass < 1.0:
            raise ValueError("airmass must be >= 1")
        if outer_scale_m <= 0 or r0_zenith_m <= 0:
            raise ValueError("outer_scale_m and r0_zenith_m must be > 0")
        if subpixel == "fourier":
            subpixel = "oversampled"
        if subpixel not in ("oversampled", "bilinear"):
            raise ValueError(f"subpixel={subpixel!r}: one of 'oversampled', 'bilinear'")
        self.pupil = pupil
        self.layers = layers
        self.n_px = int(pupil.n_px)
        self.pixel_m = float(pupil.diameter_m) / self.n_px
        self.wavelengths_m = np.asarray(wavelengths_m, dtype=float).ravel()
        if self.wavelengths_m.size == 0:
            raise ValueError("at least one wavelength")
        self.duration_s = float(duration_s)
        self.airmass = float(airmass)
        self.zenith_rad = refraction.zenith_from_airmass(self.airmass)
        self.outer_scale_m = float(outer_scale_m)
        self.r0_zenith_m = float(r0_zenith_m)
        self.reference_wavelength_m = float(reference_wavelength_m)
        self.parallactic_angle_rad = float(parallactic_angle_rad)
        self.chromatic_shift = bool(chromatic_shift)
        self.site = site
        self.density_weighted = bool(density_weighted)
        self.subpixel = subpixel
        self.oversampling = int(oversampling) if subpixel == "oversampled" else 1
        if self.oversampling < 1:
            raise ValueError("oversampling must be >= 1")
        self.enabled = bool(enabled)
        self.fine_pixel_m = self.pixel_m / self.oversampling
        self.index_chromatism = bool(index_chromatism)
        refr = np.array([float(site.index(w)) - 1.0 for w in self.wavelengths_m])
        #: OPD scale of each wavelength row: (n - 1) / (n(reference) - 1), or 1
        self.index_ratio = (refr / (float(site.index(self.reference_wavelength_m)) - 1.0) if self.index_chromatism
                            else np.ones_like(refr))
        self._index_ratio32 = self.index_ratio.astype(np.float32)[:, None]

        nl, nw = layers.n_layers, self.wavelengths_m.size
        # DAR: signed shift along the parallactic direction, (n_layers, n_wavelengths) [m]
        if self.chromatic_shift and self.zenith_rad > 0:
            self.dar_shifts_m = np.asarray(refraction.dar_shift_m(
                layers.heights_m[:, None], self.wavelengths_m[None, :], self.reference_wavelength_m,
                self.zenith_rad, site=site, density_weighted=self.density_weighted), dtype=float)
        else:
            self.dar_shifts_m = np.zeros((nl, nw))
        u = np.array([np.cos(self.parallactic_angle_rad), np.sin(self.parallactic_angle_rad)])
        self.dar_offsets_m = self.dar_shifts_m[:, :, None] * u[None, None, :]   # (L, W, 2) = (x, y)
        self.velocities_mps = layers.velocities_mps                               # (L, 2) = (vx, vy)

        self._data = np.zeros(0, dtype=np.float32)
        self._bases = np.zeros(nl, dtype=np.int64)
        self._plane_ny = np.zeros(nl, dtype=np.int64)
        self._plane_nx = np.zeros(nl, dtype=np.int64)
        self._origin = np.zeros((nl, 2))        # fine offset (oy, ox) at t = 0 without DAR
        self._fine_shape = np.zeros((nl, 2), dtype=np.int64)
        for l in range(nl):
            self._origin[l], self._fine_shape[l] = self._layer_geometry(l)
        need = 4 * int(np.sum(np.prod(self._fine_shape, axis=1)))
        if self.enabled and need > max_screen_bytes:
            raise MemoryError(f"the phase screens would take {need / 1e9:.2f} GB (> max_screen_bytes="
                              f"{max_screen_bytes / 1e9:.2f} GB): shorten duration_s or lower the sampling")
        if self.enabled and nl > 0:
            self._build(_layer_rngs(seed, nl))

    # ------------------------------------------------------------------ construction
    def _layer_geometry(self, l: int):
        """Fine-grid origin offset (oy, ox) and crop (ny, nx) of layer l (multiples of k)."""
        k, n, dlt = self.oversampling, self.n_px, self.fine_pixel_m
        margin = 2
        v = self.velocities_mps[l]
        d = self.dar_offsets_m[l]                          # (W, 2) as (x, y)
        origin, size = [], []
        for axis, comp in ((0, 1), (1, 0)):               # fine axis 0 = y (comp 1), axis 1 = x (comp 0)
            travel = -v[comp] * self.duration_s / dlt
            lo = min(0.0, travel) + d[:, comp].min() / dlt
            hi = max(0.0, travel) + d[:, comp].max() / dlt
            c0 = margin - lo
            extent = c0 + hi + k * (n - 1) + 2 + margin
            nfine = int(np.ceil(extent / k)) * k
            origin.append(c0)
            size.append(nfine)
        return np.array(origin), tuple(size)

    def _generation_box(self, crop) -> tuple:
        """FFT box of a layer: the crop plus a guard of L0 in both directions (fast sizes)."""
        guard = int(np.ceil(self.outer_scale_m / self.fine_pixel_m))
        return tuple(scipy.fft.next_fast_len(int(c) + guard, real=True) for c in crop)

    def _build(self, rngs):
        k, dlt = self.oversampling, self.fine_pixel_m
        planes, total = [], 0
        r0_layers = self.r0_zenith_m * self.airmass ** -0.6 * np.maximum(self.layers.fractions, 1e-300) ** -0.6
        for l in range(self.layers.n_layers):
            crop = tuple(int(c) for c in self._fine_shape[l])
            if self.layers.fractions[l] == 0:
                scr = np.zeros(crop, dtype=np.float32)
            else:
                scr = _von_karman_screen(self._generation_box(crop), crop, dlt, self.outer_scale_m, rngs[l])
                scr *= np.float32(r0_layers[l] ** (-5.0 / 6.0) * R0_WAVELENGTH_M / (2 * np.pi))
            py, px = crop[0] // k, crop[1] // k
            poly = np.ascontiguousarray(scr.reshape(py, k, px, k).transpose(1, 3, 0, 2))
            del scr
            self._bases[l] = total
            self._plane_ny[l], self._plane_nx[l] = py, px
            planes.append(poly.ravel())
            total += poly.size
        self._data = np.concatenate(planes) if planes else np.zeros(0, dtype=np.float32)
        self._data.setflags(write=False)

    # ------------------------------------------------------------------ properties
    @property
    def n_wavelengths(self) -> int:
        return int(self.wavelengths_m.size)

    @property
    def n_layers(self) -> int:
        return self.layers.n_layers

    @property
    def distances_m(self) -> np.ndarray:
        """Layer distances along the line of sight, h X [m]."""
        return self.layers.heights_m * self.airmass

    @property
    def r0_m(self) -> float:
        """Total r0 at 500 nm along the line of sight [m] (zenith value x X^(-3/5))."""
        return self.r0_zenith_m * self.airmass ** -0.6

    def r0_at(self, wavelength_m: float) -> float:
        """Total r0 [m] at ``wavelength_m`` along the line of sight."""
        return self.r0_m * (wavelength_m / R0_WAVELENGTH_M) ** 1.2

    @property
    def v_eff_mps(self) -> float:
        return self.layers.v_eff_mps

    def tau0_at(self, wavelength_m: float = R0_WAVELENGTH_M) -> float:
        """Coherence time 0.314 r0(lambda) / v_eff [s]."""
        return tau0_s(self.r0_at(wavelength_m), self.v_eff_mps)

    @property
    def nbytes(self) -> int:
        """Memory held by the screens [bytes]."""
        return int(self._data.nbytes)

    # ------------------------------------------------------------------ sampling
    def fine_offsets(self, t_s: float) -> np.ndarray:
        """Fine-grid offsets (n_layers, n_wavelengths, 2) = (oy, ox) of every footprint at t [s]."""
        if not (-1e-12 <= t_s <= self.duration_s * (1 + 1e-9) + 1e-12):
            raise ValueError(f"t_s={t_s}: outside the screens' time span [0, {self.duration_s}] s")
        shift = (self.dar_offsets_m - self.velocities_mps[:, None, :] * t_s) / self.fine_pixel_m  # (L, W, 2) x,y
        off = np.empty_like(shift)
        off[..., 0] = self._origin[:, None, 0] + shift[..., 1]
        off[..., 1] = self._origin[:, None, 1] + shift[..., 0]
        return off

    def opd_m(self, t_s: float, out: Optional[np.ndarray] = None, n_rows: Optional[int] = None) -> np.ndarray:
        """OPD [m] at time t [s] for each wavelength: float32 (n_wavelengths, n_px * n_px).

        Row w is the sum over layers of the screen seen at wavelength w's DAR footprint
        (pupil pixel order of ``pupil.grid``: x fastest), times ``index_ratio[w]`` with
        ``index_chromatism``.  Phase = 2 pi OPD / lambda.

        ``n_rows``: compute only the first ``n_rows`` wavelength rows (the loop's sensor rows in
        a frame without science outputs); the other rows of ``out`` are left as they were. The
        computed rows are the same numbers as in a call for all rows.
        """
        n2 = self.n_px * self.n_px
        if out is None:
            out = np.empty((self.n_wavelengths, n2), dtype=np.float32)
        elif out.shape != (self.n_wavelengths, n2) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous float32 array of shape {(self.n_wavelengths, n2)}")
        n = self.n_wavelengths if n_rows is None else int(n_rows)
        if not 1 <= n <= self.n_wavelengths:
            raise ValueError(f"n_rows={n_rows}: between 1 and {self.n_wavelengths}")
        if not self.enabled or self.n_layers == 0:
            if not (-1e-12 <= t_s <= self.duration_s * (1 + 1e-9) + 1e-12):
                raise ValueError(f"t_s={t_s}: outside [0, {self.duration_s}] s")
            out[:n] = 0.0
            return out
        rows = out if n == self.n_wavelengths else out[:n]
        _accumulate_layers(self._data, self._bases, self._plane_ny, self._plane_nx, self.oversampling,
                           np.ascontiguousarray(self.fine_offsets(t_s)[:, :n]), self.n_px, rows)
        if self.index_chromatism:
            rows *= self._index_ratio32[:n]
        return out

    def fine_screen(self, layer: int) -> np.ndarray:
        """The fine-grid OPD screen [m] of one layer (a copy, (ny, nx) = (y, x)); for tests/plots."""
        k = self.oversampling
        py, px = int(self._plane_ny[layer]), int(self._plane_nx[layer])
        poly = self._data[self._bases[layer]:self._bases[layer] + k * k * py * px].reshape(k, k, py, px)
        return np.ascontiguousarray(poly.transpose(2, 0, 3, 1).reshape(py * k, px * k))

    # ------------------------------------------------------------------ from the run config
    @classmethod
    def from_config(cls, atmosphere: AtmosphereConfig, condition: ConditionConfig, pupil: Pupil,
                    wavelengths_m: Sequence[float], duration_s: float, *, airmass: float, seed: int,
                    reference_wavelength_m: float, **overrides) -> "Atmosphere":
        """Atmosphere of the ``atmosphere`` block (profile, L0, site, parallactic angle, chromatic
        shift, density weighting, subpixel, enabled) under ``condition`` (seeing, wind) at
        ``airmass``, its screens drawn from ``seed``; the DAR footprints and the index chromatism
        are relative to ``reference_wavelength_m`` (the R-WFS's). ``overrides`` go to the constructor.
        """
        a, cond = atmosphere, condition
        prof = condition_profile(a, cond)
        site = refraction.Site(pressure_pa=float(a.pressure_hpa) * 100.0,
                               temperature_k=float(a.temperature_c) + 273.15,
                               relative_humidity=float(a.relative_humidity), co2_ppm=float(a.co2_ppm))
        kwargs = dict(
            airmass=float(airmass), outer_scale_m=float(a.outer_scale_m),
            seed=int(seed), reference_wavelength_m=float(reference_wavelength_m),
            parallactic_angle_rad=np.deg2rad(float(a.parallactic_angle_deg)),
            chromatic_shift=bool(a.chromatic_shift), site=site,
            density_weighted=bool(a.density_weighted_height),
            subpixel=str(a.subpixel), enabled=bool(a.enabled), index_chromatism=bool(a.index_chromatism))
        kwargs.update(overrides)
        return cls(pupil, prof, r0_m(float(cond.seeing_arcsec)), wavelengths_m, float(duration_s), **kwargs)

    @classmethod
    def for_run(cls, run: ConfigLike, pupil: Pupil, wavelengths_m: Sequence[float],
                duration_s: Optional[float] = None, **overrides) -> "Atmosphere":
        """:meth:`from_config` with the blocks of a run config (any form; tests and benchmarks),
        over ``duration_s`` (default: the run's)."""
        c = as_structured(run)
        if duration_s is None:
            duration_s = run_duration_s(c)
        return cls.from_config(c.atmosphere, c.condition, pupil, wavelengths_m, duration_s, airmass=c.airmass,
                               seed=c.seed, reference_wavelength_m=c.xao.rwfs.wavelength_m, **overrides)


# --------------------------------------------------------------------------- benchmark
def bench_atmosphere(n_px: int = 120, n_frames: int = 200, repeats: int = 5, rate_hz: float = 4000.0,
                     airmass: float = 1.27, seed: int = 1) -> float:
    """Milliseconds per frame of :meth:`Atmosphere.opd_m` (minimum over ``repeats``):
    10-layer Paranal profile at p50, 7 wavelengths (1600, 925 and the 5 science ones)."""
    pupil = make_pupil(n_px)
    prof = scale_winds(layer_profile(as_structured(compose(["atmosphere=paranal10"])).atmosphere), 9.5)
    wl = [1600e-9, 925e-9] + list(SCIENCE_WAVELENGTHS_M)
    atm = Atmosphere(pupil, prof, r0_m(0.76), wl, duration_s=n_frames / rate_hz, airmass=airmass,
                     parallactic_angle_rad=0.3, seed=seed)
    out = np.empty((len(wl), n_px * n_px), dtype=np.float32)
    atm.opd_m(0.0, out)                      # compile / warm up
    times = np.arange(n_frames) / rate_hz
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for t in times:
            atm.opd_m(t, out)
        best = min(best, (time.perf_counter() - t0) / n_frames)
    return best * 1e3
