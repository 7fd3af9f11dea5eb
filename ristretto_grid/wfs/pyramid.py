"""Pyramid wavefront sensor: an N-sided glass pyramid in the focal plane (SPEC section 3).

Optics (Fraunhofer, sampled, periodic)
--------------------------------------
pupil field ``E = t exp(2 pi i opd / lambda)`` (``n x n`` px spanning D)
  -> FFT zero-padded to ``N = padding * n``: focal plane sampled at ``q = padding`` samples
     per lambda/D over a square field of ``n`` lambda/D. The samples are offset from the
     optical axis (the PSF centre and the pyramid apex) by ``focal_offset`` samples, a
     pupil-plane ramp folded into the pupil transmission, so that the apex lies between
     samples and no sample sits on a face edge (a sample there would send its light as a
     plane wave over the whole output plane): (1/2, 1/2) for an even number of faces
     (hcipy's ``PyramidWavefrontSensorOptics`` sampling, reproduced by the tests to
     float32 precision for 4 faces with a circular field stop); (0, 1/2) for 3 faces,
     which keeps the mirror symmetry about the vertical axis (the 270 deg edge) and puts
     the apex between the two central samples. A square grid cannot be 3-fold
     symmetric: at padding 3 (32 px, clear pupil) the 3 pupil images get 0.227, 0.237,
     0.237 of the light (0.216-0.246 with a (1/2, 1/2) offset) and the tilt sensitivity
     differs by 3 % between the pupil directions and the edge directions; it is 6 % above
     its padding-6 value (focal sampling error of q = 3)
  -> pyramid phase mask ``exp(i phi)`` with
     ``phi(m) = -(2 pi / N) max_k s_k . (m + delta)``:
     face ``k`` (the sector of the focal plane around direction ``d_k``) is a linear phase
     ramp that moves its part of the light by exactly ``s_k`` pupil pixels; ``phi`` is the
     max of the face planes, so it is continuous (a sampled glass roof); ``delta`` is the
     position of the mask relative to the PSF (modulation)
  -> inverse FFT: the pupil plane, ``N x N`` pixels at the input pixel pitch, holding one
     pupil image per face, upright (a relay of two lenses, i.e. two forward transforms as
     in hcipy, would invert the whole frame about its centre; orientation is a convention).

Geometry
--------
Face directions ``d_k`` at angles ``a0 + 2 pi k / sides`` (``a0`` = 90 deg for 3 sides: one
pupil image straight up (+y, i.e. growing row index), the others at 210 and 330 deg;
``a0`` = 45 deg for 4 sides: a 2 x 2 square). The pupil images are centred on
``c + s_k`` with ``c`` the field centre and ``s_k = b * round(r d_k / b)`` an integer number
of detector pixels ``b``, so every pupil image is an exact pixel copy and is aligned with
the detector pixels. The radius ``r`` maximises the smallest distance between pupil
centres in the periodic field (which is the FFT's) subject to every pupil image lying
inside the field: for 3 sides ``r = N / (2 sqrt 3)`` (``0.866 n`` at padding 3: centres
``1.5 n`` apart, gaps of ``0.5 n``); for 4 sides ``s = N / 4`` per axis (``0.75 n``, also
``1.5 n`` apart). Padding must be an integer; 3 sides need ``padding >= 3`` (2.37 strictly),
4 sides ``padding >= 2``.

Detector: the full ``N x N`` plane binned in ``b x b`` blocks, ``padding * n_subap`` pixels
across; each pupil image covers ``n_subap x n_subap`` pixels. Normalised to the incident
photons (sum exactly 1: the FFT field is periodic, no light leaves it).

Modulation: a tip-tilt circle of radius ``modulation_lod`` lambda/D sampled by
``modulation_steps`` points ``a_j = 2 pi j / steps`` per frame, intensities summed with
equal weights. Moving the PSF by a tilt is done, equivalently, by moving the mask by
``-delta`` (a phase ramp in the pupil changes no intensity), so a frame costs one forward
FFT and ``steps`` inverse FFTs. Sampling rule: adjacent points at most 1 lambda/D apart,
``steps >= 2 pi r`` (warned otherwise).

Polychromatic: the glass pyramid deviates all wavelengths by (nearly) the same angle (glass
dispersion neglected), so in lambda/D units its mask, and the pupil positions, are the
same at every wavelength; the focal sampling in physical units scales with lambda (q
samples per lambda/D at each lambda). Per wavelength the phase is ``2 pi opd / lambda``
and a modulation radius of ``modulation_lod`` at ``wavelength_m`` (a mirror angle) is
``modulation_lod * wavelength_m / lambda`` lambda/D. Images are summed with weights (equal
photon fractions by default).
"""
from __future__ import annotations

import math
import warnings
from typing import Optional, Sequence

import numpy as np
import scipy.fft as sfft

from .base import (IntensityWFS, _accumulate_abs2_binned, _accumulate_windows_rows,
                   pupil_field)


def _default_angle0(sides: int) -> float:
    if sides == 3:
        return math.pi / 2
    if sides == 4:
        return math.pi / 4
    return math.pi / 2


def _shifts(sides: int, radius_px: float, b: int, angle0: float) -> np.ndarray:
    """Integer pupil-image shifts (dy, dx) in pupil pixels, multiples of ``b``."""
    a = angle0 + 2 * math.pi * np.arange(sides) / sides
    d = np.stack([np.sin(a), np.cos(a)], axis=1) * radius_px
    return (b * np.round(d / b)).astype(int)


def _min_periodic_distance(shifts: np.ndarray, period: int) -> float:
    """Smallest distance between pupil centres, periodic images included (pixels)."""
    best = float(period)
    k = len(shifts)
    for i in range(k):
        for j in range(i + 1, k):
            d = shifts[i] - shifts[j]
            d = (d + period / 2) % period - period / 2
            best = min(best, float(np.hypot(*d)))
    return best


def pyramid_geometry(n_px: int, n_subap: int, sides: int, padding: int,
                     separation_px: Optional[float] = None):
    """Pupil-image shifts for an ``sides``-sided pyramid in a ``padding * n_px`` field.

    Returns ``(shifts (sides, 2) int [dy, dx] pupil px, origin_px (2,) int)`` where
    ``origin_px`` is the top-left pixel of the undeviated pupil (the field centre minus
    half a pupil). Raises ValueError when the pupil images would overlap or leave the field.
    """
    b = n_px // n_subap
    N = padding * n_px
    nb = N // b
    origin = b * ((nb - n_subap) // 2)
    a0 = _default_angle0(sides)
    lo_fit = -origin             # a shift keeps the pupil inside [0, N)
    hi_fit = N - n_px - origin

    def fits(sh):
        return bool(np.all(sh >= lo_fit) and np.all(sh <= hi_fit))

    if separation_px is None:
        best = None
        r_min = n_px / (2 * math.sin(math.pi / sides))
        for r in np.arange(r_min, N, 0.25 * b):
            sh = _shifts(sides, r, b, a0)
            if not fits(sh):
                continue
            dmin = _min_periodic_distance(sh, N)
            if best is None or dmin > best[0] + 1e-9:
                best = (dmin, sh)
        if best is None:
            raise ValueError(f"padding={padding}: {sides} pupil images of {n_px} px do not fit "
                             f"in a {N} px field without overlapping (3 sides need padding >= 3)")
        shifts = best[1]
    else:
        shifts = _shifts(sides, float(separation_px), b, a0)
        if not fits(shifts):
            raise ValueError(f"separation_px={separation_px}: pupil images leave the {N} px field")
    if _min_periodic_distance(shifts, N) < n_px:
        raise ValueError(f"padding={padding}, sides={sides}: pupil images overlap")
    return shifts, np.array([origin, origin])


class PyramidWFS(IntensityWFS):
    """N-sided pyramid WFS (unmodulated by default), read as normalised intensities.

    Parameters
    ----------
    pupil : Pupil
        from :func:`ristretto_grid.optics.pupil.make_pupil`.
    wavelength_m : float
        sensing (central) wavelength [m].
    n_subap : int
        detector pixels across each pupil image (must divide ``pupil.n_px``).
    sides : int
        faces of the pyramid (3 or 4; any >= 3 works geometrically).
    modulation_lod : float
        modulation radius [lambda/D at ``wavelength_m``]; 0 = unmodulated.
    modulation_steps : int
        points on the modulation circle per frame.
    padding : int
        focal-plane sampling [samples per lambda/D] = field width / pupil width.
    polychromatic_wavelengths_m : sequence of float or None
        wavelengths to sum (None: monochromatic at ``wavelength_m``).
    polychromatic_weights : sequence of float or None
        photon fraction of each wavelength (None: equal); normalised to sum 1.
    valid_threshold : float
        minimum illuminated fraction of a subaperture for its pixels to be valid.
    separation_px : float or None
        distance of the pupil-image centres from the field centre [pupil px] (None: the
        optimum described in the module docstring).
    field_stop_lod : float or None
        radius [lambda/D] of a circular field stop on the pyramid (None: the full square
        field of +-n_px/2 lambda/D that the pupil sampling allows).
    """

    def __init__(self, pupil, wavelength_m: float = 1600e-9, n_subap: int = 60, sides: int = 3,
                 modulation_lod: float = 0.0, modulation_steps: int = 12, padding: int = 3,
                 polychromatic_wavelengths_m: Optional[Sequence[float]] = None,
                 polychromatic_weights: Optional[Sequence[float]] = None,
                 valid_threshold: float = 0.5, separation_px: Optional[float] = None,
                 field_stop_lod: Optional[float] = None):
        n = self._init_geometry(pupil, wavelength_m, n_subap)
        if int(padding) != padding or padding < 2:
            raise ValueError(f"padding={padding}: an integer >= 2 (samples per lambda/D)")
        if sides < 3:
            raise ValueError(f"sides={sides}: a pyramid has at least 3 faces")
        if modulation_lod < 0:
            raise ValueError(f"modulation_lod={modulation_lod}: must be >= 0")
        self.sides = int(sides)
        self.padding = int(padding)
        self.modulation_lod = float(modulation_lod)
        self.modulation_steps = int(modulation_steps) if modulation_lod > 0 else 1
        if modulation_lod > 0:
            need = self.min_modulation_steps(modulation_lod)
            if self.modulation_steps < need:
                warnings.warn(f"modulation_steps={modulation_steps} samples a {modulation_lod} lambda/D "
                              f"circle with points {2 * math.pi * modulation_lod / modulation_steps:.2f} "
                              f"lambda/D apart; >= {need} keep them within 1 lambda/D", stacklevel=2)
        N = self.padding * n
        self.n_fft = N
        self.shifts_px, origin = pyramid_geometry(n, self.n_subap, self.sides, self.padding, separation_px)
        nb = N // self.bin
        self.detector_shape = (nb, nb)
        # top-left detector pixel of each pupil image
        self.pupil_origins = ((origin + self.shifts_px) // self.bin).astype(int)
        self._origin_px = origin
        self.field_stop_lod = None if field_stop_lod is None else float(field_stop_lod)
        #: focal samples sit at (m + focal_offset) / N [samples, (dy, dx)] from the apex
        self.focal_offset = (0.5, 0.5) if self.sides % 2 == 0 else (0.0, 0.5)

        if polychromatic_wavelengths_m is None:
            lams = np.array([self.wavelength_m])
            w = np.array([1.0])
        else:
            lams = np.asarray(polychromatic_wavelengths_m, dtype=float)
            w = np.ones(lams.size) if polychromatic_weights is None else np.asarray(polychromatic_weights, float)
            if w.shape != lams.shape or np.any(w < 0) or w.sum() <= 0:
                raise ValueError("polychromatic_weights: one non-negative weight per wavelength")
        self.wavelengths_m = lams
        self.weights = w / w.sum()

        t = self._transmission
        # sub-sample focal shift: E(m + o) = FFT[e(x) exp(-2 pi i (o_y y + o_x x) / N)] (pupil at offset 0)
        oy, ox = self.focal_offset
        iy, ix = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
        ramp = np.exp(-2j * np.pi * (oy * iy + ox * ix) / N)
        self._t = (t.reshape(n, n) * ramp).astype(np.complex64).ravel()
        # masks: one per (wavelength, modulation point); shared when identical
        self._masks = []       # list (per wavelength) of list of complex64 (N, N)
        cache = {}
        for lam in lams:
            r_lod = self.modulation_lod * self.wavelength_m / lam
            key = round(r_lod, 12)
            if key not in cache:
                cache[key] = [self._make_mask(d) for d in self._modulation_offsets(r_lod)]
            self._masks.append(cache[key])
        self._pupil_buf = np.zeros((n, n), dtype=np.complex64)
        self._focal_buf = np.empty((N, N), dtype=np.complex64)
        # windowed read-out: the output-plane rows of the pupil-image windows (see image())
        b, s_ = self.bin, self.n_subap
        rows = np.unique(np.concatenate([np.arange(oy * b, (oy + s_) * b) for oy, _ in self.pupil_origins]))
        self._win_rows = rows.astype(np.intp)
        self._win_row0 = np.array([int(np.searchsorted(rows, oy * b)) for oy, _ in self.pupil_origins], dtype=np.intp)
        self._win_oy = np.ascontiguousarray(self.pupil_origins[:, 0], dtype=np.intp)
        cut = np.nonzero(np.diff(rows) != 1)[0] + 1
        self._win_blocks = [(int(r[0]), int(r[-1]) + 1) for r in np.split(rows, cut)]   # contiguous row runs
        self._win_row_full = np.ascontiguousarray(rows[self._win_row0], dtype=np.intp)   # window starts in N x N
        self._win_ox = np.ascontiguousarray(self.pupil_origins[:, 1], dtype=np.intp)
        self._init_signals(valid_threshold)

    # ------------------------------------------------------------------ construction
    @staticmethod
    def min_modulation_steps(modulation_lod: float) -> int:
        """Points needed to keep adjacent modulation points within 1 lambda/D: ceil(2 pi r)."""
        return max(1, int(math.ceil(2 * math.pi * modulation_lod - 1e-9)))

    def _modulation_offsets(self, r_lod: float) -> np.ndarray:
        """Mask offsets ``delta`` (focal px, (dy, dx)) for each modulation point."""
        if r_lod == 0:
            return np.zeros((1, 2))
        a = 2 * math.pi * np.arange(self.modulation_steps) / self.modulation_steps
        q = self.padding
        return np.stack([np.sin(a), np.cos(a)], axis=1) * (r_lod * q)

    def _make_mask(self, delta: np.ndarray) -> np.ndarray:
        N = self.n_fft
        # focal samples at (m + offset) / N: the apex and the PSF centre lie between samples
        # and no sample sits on a face edge (see the module docstring)
        m = np.fft.fftfreq(N, 1.0 / N)
        my, mx = (m + self.focal_offset[0])[:, None], (m + self.focal_offset[1])[None, :]
        faces = np.stack([sy * (my + delta[0]) + sx * (mx + delta[1]) for sy, sx in self.shifts_px])
        phi = -(2 * math.pi / N) * faces.max(axis=0)
        # place the undeviated pupil at the field centre: exact integer shift by origin
        oy, ox = self._origin_px
        phi = phi - (2 * math.pi / N) * (oy * my + ox * mx)
        mask = np.exp(1j * phi)
        if self.field_stop_lod is not None:   # stop fixed on the pyramid (moves with delta)
            q = self.padding
            mask[np.hypot(my + delta[0], mx + delta[1]) > self.field_stop_lod * q] = 0
        return mask.astype(np.complex64)

    # ------------------------------------------------------------------ per frame
    def image(self, opd_m: np.ndarray, windows_only: bool = False) -> np.ndarray:
        """Noiseless detector frame (float32, ``detector_shape``), fraction of photons per pixel.

        ``windows_only=True``: only the ``n_subap x n_subap`` window of each pupil image is
        computed (the other pixels are 0, so the frame no longer sums to 1): the inverse
        transform is done along the columns first, then along only the rows the windows cover
        (2/3 of them for 3 faces), and only the windows are binned. The valid pixels, hence
        the signal, are those of the full frame (to float32 rounding).
        """
        opd = self._check_opd(opd_m)
        out = np.zeros(self.detector_shape, dtype=np.float32)
        buf = self._focal_buf
        for lam, w, masks in zip(self.wavelengths_m, self.weights, self._masks):
            pupil_field(self._t, opd, 2 * math.pi / lam, self._pupil_buf)
            f = self._spectrum(self._pupil_buf)
            scale = float(w) / (len(masks) * self._flux)
            for mask in masks:
                if windows_only:
                    g = self._windowed_fields_inplace(f, mask)
                    _accumulate_windows_rows(g, self._win_row_full, g, self._win_row_full, self._win_oy,
                                             self._win_ox, self.n_subap, self.bin, scale, out)
                else:
                    np.multiply(f, mask, out=buf)
                    g = sfft.ifft2(buf, workers=1, overwrite_x=True)
                    _accumulate_abs2_binned(g, self.bin, scale, out)
        return out

    # ------------------------------------------------------------------ propagation helpers
    def _windowed_fields(self, spectrum: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Output-plane field on the window rows for a focal spectrum and one mask."""
        buf = self._focal_buf
        np.multiply(spectrum, mask, out=buf)
        g = sfft.ifft(buf, axis=0, workers=1, overwrite_x=True)
        return sfft.ifft(g[self._win_rows], axis=1, workers=1, overwrite_x=True)

    def _windowed_fields_inplace(self, spectrum: np.ndarray, mask: np.ndarray,
                                 buf: Optional[np.ndarray] = None) -> np.ndarray:
        """:meth:`_windowed_fields` in an ``N x N`` buffer (returned; default the focal buffer):
        the row transforms on the contiguous blocks of window rows in place, no gathered copy.
        Per row the same transforms of the same numbers, so the same window fields (the other
        rows hold the column transform only); the window rows start at ``_win_row_full``."""
        buf = self._focal_buf if buf is None else buf
        np.multiply(spectrum, mask, out=buf)
        g = sfft.ifft(buf, axis=0, workers=1, overwrite_x=True)
        if g is not buf and not np.shares_memory(g, buf):     # an FFT that did not work in place
            buf[...] = g
        for a, b in self._win_blocks:
            h = sfft.ifft(buf[a:b], axis=1, workers=1, overwrite_x=True)
            if not np.shares_memory(h, buf):
                buf[a:b] = h
        return buf

    def _spectrum(self, field: np.ndarray) -> np.ndarray:
        """Focal-plane spectrum of an ``n x n`` pupil field, zero-padded to ``N x N``: pruned
        forward FFT (the ``n`` rows of the pupil first, then all ``N`` columns)."""
        N = self.n_fft
        f = sfft.fft(field, n=N, axis=1, workers=1)
        return sfft.fft(f, n=N, axis=0, workers=1, overwrite_x=True)

    # ------------------------------------------------------------------ calibration
    def linear_response(self, modes_opd_m: np.ndarray, progress=None) -> np.ndarray:
        """Exact first-order signal response [signal units per m OPD] to each mode around a flat
        wavefront, ``(n_signals, n_modes)`` float32: the derivative that a push-pull
        interaction matrix approximates to O(amplitude^2).

        ``dI = sum_(lambda, step) 2 Re(conj(E0) dE)`` with ``dE`` the pyramid's (linear) image of
        the field ``i k m e0`` and ``E0`` the reference fields, then the derivative of the
        normalised signal ``n I_v / sum(I_v)``. It costs one propagation per modulation point and
        mode instead of two, the point of it for the 32-point modulated bootstrap sensor.
        """
        modes = np.asarray(modes_opd_m)
        n_modes = modes.shape[0]
        n = self.n_px
        ref_fields = []                  # per wavelength: (k, weight scale, [E0 per mask])
        for lam, w, masks in zip(self.wavelengths_m, self.weights, self._masks):
            e0 = np.empty((n, n), dtype=np.complex64)
            pupil_field(self._t, np.zeros(n * n), 2 * math.pi / lam, e0)
            F0 = self._spectrum(e0)
            ref_fields.append((2 * math.pi / lam, float(w) / (len(masks) * self._flux), e0,
                               [self._windowed_fields(F0, m) for m in masks]))
        ref = self.image(np.zeros(n * n), windows_only=True)
        Iv = np.take(ref.ravel(), self.valid_index).astype(np.float64)
        S = Iv.sum()
        D = np.empty((self.n_signals, n_modes), dtype=np.float32)
        dimg = np.zeros(self.detector_shape, dtype=np.float64)
        # the windowed propagation in place in one N x N buffer (_windowed_fields_inplace): per
        # row the same transforms of the same numbers, so the same D (tests/test_calibration.py)
        buf = np.empty((self.n_fft, self.n_fft), dtype=np.complex64)
        for i in range(n_modes):
            dimg[:] = 0.0
            m = modes[i].reshape(n, n)
            for (k, scale, e0, E0s), masks in zip(ref_fields, self._masks):
                dF = self._spectrum((1j * k * m * e0).astype(np.complex64))
                for mask, E0 in zip(masks, E0s):
                    self._windowed_fields_inplace(dF, mask, buf)
                    _accumulate_windows_rows(E0, self._win_row0, buf, self._win_row_full, self._win_oy, self._win_ox,
                                             self.n_subap, self.bin, 2.0 * scale, dimg)
            dIv = np.take(dimg.ravel(), self.valid_index)
            D[:, i] = self._norm * (dIv / S - Iv * (dIv.sum() / (S * S)))
            if progress is not None:
                progress(i + 1, n_modes)
        return D

    # ------------------------------------------------------------------ diagnostics
    def pupil_windows(self) -> np.ndarray:
        """Boolean detector mask of the ``n_subap x n_subap`` box of every pupil image."""
        m = np.zeros(self.detector_shape, dtype=bool)
        s = self.n_subap
        for oy, ox in self.pupil_origins:
            m[oy:oy + s, ox:ox + s] = True
        return m

