"""Error terms of the Fourier (PSD) model: controller, WFS sensing, and the residual PSDs.

All PSDs are OPD PSDs [m^2 / (cycles/m)^2] on a :class:`~ristretto_grid.fourier.psd.FrequencyGrid`
(see :mod:`ristretto_grid.fourier.psd`), following Rigaut et al. (1998), Jolissaint et al.
(2006) and TIPTOP's P3 ``fourierModel`` (Neichel et al. 2021), with two departures stated
where they are made: the pyramid aliasing uses the pyramid's own optical filter (not the
Shack-Hartmann gradient), and layers add in power (independent layers), not in amplitude.

Controller (SPEC section 4)
---------------------------
The loop's temporal response is :class:`ristretto_grid.servo.Integrator` (integrator with leak
on a measurement delayed by ``d`` frames): rejection ``E(f)``, closed loop ``H = 1 - E`` and
the noise gain ``<|H|^2>``. With ``g = 1, d = 1, leak = 0`` the loop is a pure one-frame
delay (``c_k = phi_{k-1}``). The e2e simulation samples the turbulence once per frame, so no
frame-integration sinc is applied. Each layer's temporal frequency is ``f = k . v`` (frozen
flow).

WFS sensing (SPEC section 3)
----------------------------
A WFS is a linear filter ``S_c(k)`` (one complex response per signal channel) followed by
pixels of pitch ``d = D / n_subap`` (integration ``Av = sinc(d kx) sinc(d ky)``) and a
least-squares reconstructor ``R(k) = conj(S Av) / |S Av|^2`` on its correction domain.

* Pyramid (Conan / P3 form): two channels ``Sx = i sign(kx)``, ``Sy = i sign(ky)`` without
  modulation; with a modulation radius ``r_m`` [lambda/D] and ``u_m = r_m / D``,
  ``Sx = (2i/pi) arcsin(kx / u_m)`` for ``|kx| < u_m``. The 3-sided pyramid is modelled as
  the 4-sided one (Schatz et al. 2021 find comparable sensitivities) with 3 pixels per
  subaperture for the read noise.
* Zernike WFS with phase shift ``theta`` and a dot of diameter ``d_dot`` lambda/D: one
  channel, ``dI/dphi = 2 P b0 sin(theta)`` with ``b0`` the dot-filtered pupil
  (N'Diaye et al. 2013), and ``I0 = |P - (1 - e^{i theta}) b0|^2`` (the derivation in
  :mod:`ristretto_grid.wfs.zernike`). Below the dot radius (``|k| D < d_dot / 2``) the dot
  also shifts the aberration itself; the response is ramped linearly to 0 at ``k = 0``.

Sensitivity and noise model
---------------------------
Photon-noise sensitivity ``s(k)`` in the convention of Chambouleyron et al. (2023, A&A
670, A153): a mode of unit RMS phase at frequency ``k`` measured with ``N`` photons has
noise variance ``1 / (N s^2)`` [rad^2]; the fundamental limit is ``s = 2``. Here
``s^2 = sum_c |S_c|^2`` for the pyramid per slope variance ``1/n_ph`` (P3's pyramid model,
``s = sqrt 2`` off the axes without modulation, falling as ``k / u_m`` below the modulation
radius), and ``s^2 = <(2 P b0 sin theta)^2 / I0>`` over the pupil for the Zernike WFS
(pi/8, 1.06 lambda/D: 0.125 on the VLT pupil, ~0.2 on a clear one; pi/2 reaches the optimum
s = 2 only in the b0 -> 1 limit). Excess noise
multiplies the photon variance by ``F``; read noise ``sigma_e`` on ``p`` pixels per
subaperture adds ``p sigma_e^2 / n_ph`` (``n_ph`` photons per subaperture and frame), so the
noise PSD (phase at the WFS wavelength, per frame) in the WFS's domain is

    W_n(k) = (A / N) (F + p sigma_e^2 / n_ph) / (s(k)^2 Av(k)^2) * noise_gain,

``A`` the pupil area; converted to OPD with ``(lambda_wfs / 2 pi)^2``. For the pyramid this
is P3's ``|R|^2 d^2 sigma^2 noise_gain`` exactly. Cross-check against the e2e sensor optics
(``tests/test_fourier.py``, 120 px, 60 subapertures): the measured s^2 of the pi/8 Zernike WFS
is 0.11-0.14 and of the unmodulated 3- and 4-sided pyramids 1.5-1.9 (pixel integration
included) between 2 and 20 cycles per pupil, against 0.125 and 2 Av^2 here. For a pyramid
modulated at 3 lambda/D the e2e optics give 0.5-0.85 above the modulation radius where the
Conan/P3 form gives 1-2: the Fourier noise of modulated pyramids is optimistic by ~3x in
variance there (kept to agree with P3).

Aliasing (pyramid and Zernike form)
-----------------------------------
Turbulence at ``k_mn = k - (m, n)/d`` (outside the WFS band) reaches the pixels through the
WFS's optical filter at its true frequency and folds onto ``k``:

    W_al(k) = sum_l w_l sum_(m,n)!=0 |R(k) . S(k_mn) Av(k_mn)|^2 W(k_mn) |H(k_mn . v_l)|^2.

For the unmodulated pyramid ``|R . S(k_mn)| <= 1`` (no ``|k_mn|/|k|`` gradient gain as for a
Shack-Hartmann), so aliasing is much weaker than in the Shack-Hartmann form.

Servo-lag and differential refraction
-------------------------------------
Per layer, the science beam at ``lambda`` sees the layer shifted by ``Delta_l`` from the
WFS beam (SPEC section 1), so its residual is ``phi - H e^{2 pi i k.Delta} phi`` and

    W_servo+dar(k) = sum_l w_l |1 - H(k . v_l) e^{2 pi i k . Delta_l}|^2 W(k),

``W_servo = sum_l w_l |E(k . v_l)|^2 W(k)`` (``Delta = 0``), split exactly as

    W_servo+dar = W_servo + W_dar + W_servo_dar,
    W_dar = sum_l w_l |1 - e^{2 pi i k . Delta_l}|^2 W(k)     (a perfect temporal response, H = 1),
    W_servo_dar = sum_l w_l 2 Re{E^*(k . v_l) (e^{-i a_l} - 1)} W(k),   a_l = 2 pi k . Delta_l,

(from ``1 - H e^{ia} = (1 - e^{ia}) + E e^{ia}``), the lag x DAR cross-term, of either sign;
computed as the difference ``W_servo+dar - W_servo - W_dar`` so that the total is unchanged.

The cross-term is negative where the lag and the footprint shift partly compensate (the
science beam's footprint leads the WFS beam's along the wind). Reporting only
``W_servo+dar - W_servo`` (clipped at zero in the WFE) would hide the DAR error.

Chromatism: the turbulence OPD scales as ``n - 1``; a correction measured at ``lambda_w``
leaves ``((n_s - n_w) / (n_w - 1))^2 W(k)`` at ``lambda_s`` in the corrected domain.

Fitting: ``W(k)`` outside the controlled domain.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ..servo import Integrator
from .psd import FrequencyGrid


# ------------------------------------------------------------------------------ WFS models
@dataclass(frozen=True, eq=False)
class WfsModel:
    """Linear sensing model of one WFS (see the module docstring).

    ``photons_per_frame`` is the number of photons reaching the detector in one frame in the
    whole pupil (flux x duty cycle x period).
    """

    kind: str                      # "pyramid" | "zernike"
    wavelength_m: float
    n_subap: int
    diameter_m: float
    pupil_area_m2: float
    photons_per_frame: float
    excess_noise_factor: float = 1.0
    read_noise_e: float = 0.0
    sides: int = 4
    modulation_lod: float = 0.0
    zernike_sensitivity2: float = 0.0   # <(2 P b0 sin theta)^2 / I0> (zernike only)
    dot_diameter_lod: float = 1.06

    @property
    def pitch_m(self) -> float:
        return self.diameter_m / self.n_subap

    @property
    def pixels_per_subap(self) -> int:
        return int(self.sides) if self.kind == "pyramid" else 1

    @property
    def photons_per_subap(self) -> float:
        return self.photons_per_frame * self.pitch_m ** 2 / self.pupil_area_m2

    def pixel_filter(self, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
        d = self.pitch_m
        return np.sinc(d * kx) * np.sinc(d * ky)

    def response(self, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
        """Optical response ``S_c(k)``, shape ``(n_channels,) + k.shape`` (pixels excluded)."""
        kx = np.asarray(kx, dtype=float)
        ky = np.asarray(ky, dtype=float)
        if self.kind == "pyramid":
            return np.stack([_pyramid_filter(kx, self.modulation_lod / self.diameter_m),
                             _pyramid_filter(ky, self.modulation_lod / self.diameter_m)])
        if self.kind == "zernike":
            k = np.hypot(kx, ky)
            ramp = np.clip(k * self.diameter_m / (0.5 * self.dot_diameter_lod), 0.0, 1.0)
            return (np.sqrt(self.zernike_sensitivity2) * ramp)[None].astype(complex)
        raise ValueError(f"unknown WFS kind {self.kind!r}")

    def sensitivity2(self, kx: np.ndarray, ky: np.ndarray) -> np.ndarray:
        """Photon-noise sensitivity squared ``s(k)^2`` (Chambouleyron et al. 2023 convention)."""
        return np.sum(np.abs(self.response(kx, ky)) ** 2, axis=0)

    @property
    def noise_factor(self) -> float:
        """``(A / N) (F + p sigma_e^2 / n_ph)`` [m^2]: per-frame noise PSD times ``s^2 Av^2``."""
        nph = self.photons_per_subap
        return (self.pupil_area_m2 / self.photons_per_frame) * (
            self.excess_noise_factor + self.pixels_per_subap * self.read_noise_e ** 2 / nph)


def _pyramid_filter(k: np.ndarray, u_mod: float) -> np.ndarray:
    out = 1j * np.sign(k)
    if u_mod > 0:
        inside = np.abs(k) <= u_mod
        out = np.where(inside, 2j / np.pi * np.arcsin(np.clip(k / u_mod, -1, 1)), out)
    return out


def zernike_sensitivity2(pupil_amplitude: np.ndarray, phase_shift_rad: float,
                         dot_diameter_lod: float, padding: int = 4) -> float:
    """``<(2 P b0 sin theta)^2 / I0>`` over the pupil for a Zernike WFS.

    ``pupil_amplitude``: ``n x n`` pupil spanning D. ``b0`` = the pupil field filtered by the
    dot (diameter ``dot_diameter_lod`` lambda/D) computed with a ``padding``-times zero-padded
    FFT; ``I0 = |P - (1 - e^{i theta}) b0|^2``; average weighted by the pupil intensity
    (a Fourier mode of unit RMS over the pupil).
    """
    p = np.asarray(pupil_amplitude, dtype=float)
    n = p.shape[0]
    m = padding * n
    big = np.zeros((m, m))
    big[:n, :n] = p
    f = np.fft.fft2(big)
    fx = np.fft.fftfreq(m) * m / padding        # lambda/D
    dot = np.hypot(fx[None, :], fx[:, None]) <= 0.5 * dot_diameter_lod
    b0 = np.real(np.fft.ifft2(f * dot))[:n, :n]
    th = phase_shift_rad
    i0 = np.abs(p - (1 - np.exp(1j * th)) * b0) ** 2
    w = p ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        s2 = np.where(w > 0, (2 * p * b0 * np.sin(th)) ** 2 / np.where(i0 > 0, i0, 1.0) / np.where(w > 0, w, 1.0), 0.0)
    return float(np.sum(w * s2) / np.sum(w))


# ------------------------------------------------------------------------------ domains
def controlled_domain(grid: FrequencyGrid, diameter_m: float, dm_actuators: int, n_modes: int,
                      wfs_subaps: Sequence[int], pupil_area_m2: Optional[float] = None) -> np.ndarray:
    """Frequencies the AO corrects: the DM square ``|kx|,|ky| < 1/(2 pitch)`` (pitch
    ``D/(n_act - 1)``), within the disc holding ``n_modes`` modes of the pupil
    (:func:`mode_radius`: KL modes are ordered by spatial frequency) and within every
    WFS's Nyquist band ``1/(2 d)``."""
    kc = (dm_actuators - 1) / (2.0 * diameter_m)
    for ns in wfs_subaps:
        kc = min(kc, ns / (2.0 * diameter_m))
    kr = mode_radius(n_modes, diameter_m, pupil_area_m2)
    return (np.abs(grid.kx) < kc) & (np.abs(grid.ky) < kc) & (grid.k < kr)


def mode_radius(n_modes: float, diameter_m: float, pupil_area_m2: Optional[float] = None) -> float:
    """Spatial frequency [cycles/m] of the disc holding ``n_modes`` modes of the pupil.

    A pupil of area ``A`` has ``A`` degrees of freedom per unit area of the frequency plane
    (cycles/m)^2 (Landau-Pollak), so ``pi k^2 A = n``: ``k = sqrt(n / (pi A))``. ``None`` takes
    ``A = D^2`` (the full D x D square: ``sqrt(n/pi)/D``). For the
    VLT pupil ``A = 0.77 D^2``: the KL modes of the quick instrument hold 20.9 degrees of freedom
    within 3 cycles per pupil (``noise_theory.low_order_weights``), against 21.8 from ``A`` and
    28.3 from ``D^2`` (``tests/test_fourier_modal.py``).
    """
    area = diameter_m ** 2 if pupil_area_m2 is None else float(pupil_area_m2)
    return float(np.sqrt(max(n_modes, 0.0) / (np.pi * area)))


# ------------------------------------------------------------------------------ term PSDs
def fitting_psd(w_open: np.ndarray, controlled: np.ndarray) -> np.ndarray:
    """Uncorrected turbulence outside the controlled domain."""
    return np.where(controlled, 0.0, w_open)


def servo_psd(grid: FrequencyGrid, w_open: np.ndarray, domain: np.ndarray, ctrl: Integrator,
              weights: np.ndarray, vx: np.ndarray, vy: np.ndarray) -> np.ndarray:
    """``sum_l w_l |E(k.v_l)|^2 W(k)`` in ``domain``."""
    kx, ky = grid.kx[domain], grid.ky[domain]
    acc = np.zeros(kx.shape)
    for w, ux, uy in zip(weights, vx, vy):
        acc += w * np.abs(ctrl.rejection(kx * ux + ky * uy)) ** 2
    out = np.zeros(grid.kx.shape)
    out[domain] = acc * w_open[domain]
    return out


def servo_dar_psd(grid: FrequencyGrid, w_open: np.ndarray, domain: np.ndarray, ctrl: Integrator,
                  weights: np.ndarray, vx: np.ndarray, vy: np.ndarray,
                  shifts_m: np.ndarray) -> np.ndarray:
    """``sum_l w_l |1 - H(k.v_l) exp(2 pi i k.Delta_l)|^2 W(k)`` in ``domain``.

    ``shifts_m``: ``(n_layers, 2)`` pupil shift of each layer between the WFS and the science
    beam [m].
    """
    kx, ky = grid.kx[domain], grid.ky[domain]
    acc = np.zeros(kx.shape)
    for w, ux, uy, (sx, sy) in zip(weights, vx, vy, shifts_m):
        h = ctrl.closed_loop(kx * ux + ky * uy)
        acc += w * np.abs(1.0 - h * np.exp(2j * np.pi * (kx * sx + ky * sy))) ** 2
    out = np.zeros(grid.kx.shape)
    out[domain] = acc * w_open[domain]
    return out


def dar_psd(grid: FrequencyGrid, w_open: np.ndarray, domain: np.ndarray, weights: np.ndarray,
            shifts_m: np.ndarray) -> np.ndarray:
    """DAR alone, the error of a perfect temporal response (``H = 1``):
    ``sum_l w_l |1 - exp(2 pi i k.Delta_l)|^2 W(k) = sum_l 2 w_l (1 - cos 2 pi k.Delta_l) W(k)``
    in ``domain`` (P3's ``differentialRefractionPSD``). ``shifts_m`` as in :func:`servo_dar_psd`."""
    kx, ky = grid.kx[domain], grid.ky[domain]
    acc = np.zeros(kx.shape)
    for w, (sx, sy) in zip(weights, shifts_m):
        acc += 2.0 * w * (1.0 - np.cos(2 * np.pi * (kx * sx + ky * sy)))
    out = np.zeros(grid.kx.shape)
    out[domain] = acc * w_open[domain]
    return out


def noise_psd(grid: FrequencyGrid, domain: np.ndarray, wfs: WfsModel, ctrl: Integrator,
              piston: Optional[np.ndarray] = None) -> np.ndarray:
    """Measurement-noise OPD PSD in ``domain`` (module docstring), with the loop's noise gain."""
    kx, ky = grid.kx[domain], grid.ky[domain]
    s2 = wfs.sensitivity2(kx, ky) * wfs.pixel_filter(kx, ky) ** 2
    with np.errstate(divide="ignore"):
        val = np.where(s2 > 0, wfs.noise_factor / np.where(s2 > 0, s2, 1.0), 0.0)
    val *= ctrl.noise_gain * (wfs.wavelength_m / (2 * np.pi)) ** 2
    out = np.zeros(grid.kx.shape)
    out[domain] = val
    if piston is not None:
        out *= piston
    return out


def aliasing_psd(grid: FrequencyGrid, domain: np.ndarray, wfs: WfsModel, ctrl: Integrator,
                 weights: np.ndarray, vx: np.ndarray, vy: np.ndarray, w_of_k,
                 n_alias: int = 2) -> np.ndarray:
    """Aliasing OPD PSD in ``domain`` (module docstring): shifts ``|m|, |n| <= n_alias``.

    ``w_of_k(kx, ky)``: the open-loop OPD PSD as a function (frequencies beyond the grid).
    """
    kx, ky = grid.kx[domain], grid.ky[domain]
    s_in = wfs.response(kx, ky) * wfs.pixel_filter(kx, ky)          # (c, npts)
    norm = np.sum(np.abs(s_in) ** 2, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        rec = np.where(norm > 0, np.conj(s_in) / np.where(norm > 0, norm, 1.0), 0.0)
    inv_d = 1.0 / wfs.pitch_m
    w = np.asarray(weights, dtype=float)[:, None]
    ux = np.asarray(vx, dtype=float)[:, None]
    uy = np.asarray(vy, dtype=float)[:, None]
    acc = np.zeros(kx.shape)
    for m in range(-n_alias, n_alias + 1):
        for n in range(-n_alias, n_alias + 1):
            if m == 0 and n == 0:
                continue
            kxm = kx - m * inv_d
            kym = ky - n * inv_d
            s = wfs.response(kxm, kym) * wfs.pixel_filter(kxm, kym)
            gain = np.abs(np.sum(rec * s, axis=0)) ** 2 * w_of_k(kxm, kym)
            h2 = np.abs(ctrl.closed_loop(kxm[None, :] * ux + kym[None, :] * uy)) ** 2   # (layers, pts)
            acc += gain * np.sum(w * h2, axis=0)
    out = np.zeros(grid.kx.shape)
    out[domain] = acc
    return out


def chromatism_psd(w_open: np.ndarray, domain: np.ndarray, refr_wfs: float, refr_sci: float) -> np.ndarray:
    """``((n_s - n_w)/(n_w - 1))^2 W(k)`` in ``domain`` (``refr_*`` are ``n - 1``)."""
    return np.where(domain, ((refr_sci - refr_wfs) / refr_wfs) ** 2 * w_open, 0.0)
