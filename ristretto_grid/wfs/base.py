"""Shared part of the intensity-based wavefront sensors (pyramid, Zernike).

Both sensors turn a pupil-plane optical path difference into a detector image and read
it as *normalised intensities minus a reference* (SPEC section 3: no slopes).

Conventions
-----------
- Input: ``opd_m``, the optical path difference in metres on the pupil grid, a flat array
  of ``n_px * n_px`` values (hcipy order: x fastest, i.e. row = y). The phase at the
  sensing wavelength is ``phi = 2 pi opd / lambda`` and the pupil field is
  ``E = t * exp(i phi)`` with ``t`` the amplitude transmission of the pupil.
- Image: the noiseless detector frame (2D float32), each detector pixel being
  ``b x b`` pupil pixels (``b = n_px // n_subap``). It is the fraction of the incident
  photons that lands on each pixel: its sum is 1 when no light leaves the frame.
- Valid pixels: the detector pixels of each pupil image whose subaperture receives at
  least ``valid_threshold`` of the intensity transmission of a fully illuminated one
  (default 0.5; 0 takes the whole ``n_subap x n_subap`` box of each pupil image, which for
  the unmodulated pyramid also catches light diffracted just outside the pupil).
  ``valid_index`` are their flat indices into the image, pupil image after pupil image.
- Signal: ``s = n_signals * I_valid / sum(I_valid) - r`` where ``r`` is the same quantity
  for the reference image (flat wavefront, zero NCPA unless :meth:`set_reference` is
  given another). The per-frame normalisation by the measured valid flux makes the signal
  independent of the photon count; the factor ``n_signals`` makes the mean normalised
  intensity 1 (values of order 1, well conditioned in float32). Flat wavefront -> 0.
"""
from __future__ import annotations

import numba
import numpy as np


def pupil_field(t, opd, k, out):
    """out[y, x] = t * exp(i k opd): ``t`` complex64 or float32 and ``opd`` flat (n*n,) [m]
    with ``k = 2 pi / lambda`` [rad/m] (or a phase [rad] with ``k = 1``), ``out`` (n, n)
    complex64. Shared by the sensors and the loop's PSF. The phase, its cosine and sine are computed in float32 with
    numpy's vectorised kernels (5x faster than a scalar float64 loop at 120 px; the field is
    complex64 anyway, phase error ~1e-7 x the phase)."""
    ph = np.multiply(opd, np.float32(k), dtype=np.float32)
    cs = np.empty((ph.size, 2), dtype=np.float32)
    np.cos(ph, out=cs[:, 0])
    np.sin(ph, out=cs[:, 1])
    np.multiply(cs.view(np.complex64).reshape(out.shape), np.reshape(t, out.shape), out=out)


@numba.njit(cache=True, fastmath=False)
def _accumulate_abs2_binned(field, b, scale, out):  # pragma: no cover - compiled
    """out[i, j] += scale * sum over the b x b block (i, j) of |field|^2."""
    ni, nj = out.shape
    for i in range(ni):
        for bi in range(b):
            y = i * b + bi
            for j in range(nj):
                acc = 0.0
                for bj in range(b):
                    v = field[y, j * b + bj]
                    acc += v.real * v.real + v.imag * v.imag
                out[i, j] += scale * acc


@numba.njit(cache=True, fastmath=False)
def _accumulate_windows(field0, field, row0, oy, ox, n_sub, b, scale, out):  # pragma: no cover - compiled
    """Binned ``Re(conj(field0) field)`` over the pupil-image windows only.

    ``field0 is field`` gives the intensity ``|field|^2``; a reference field and a field
    change give half the first-order intensity change (the caller doubles ``scale``).
    Window ``p`` is the ``n_sub x n_sub`` block of detector pixels at ``(oy[p], ox[p])``; its
    pupil-pixel rows are ``field[row0[p] : row0[p] + n_sub * b]`` and its columns
    ``ox[p] * b ...`` (the fields hold only the rows of the windows, in order).
    """
    for p in range(row0.size):
        for i in range(n_sub):
            for bi in range(b):
                y = row0[p] + i * b + bi
                for j in range(n_sub):
                    x0 = (ox[p] + j) * b
                    acc = 0.0
                    for bj in range(b):
                        u = field0[y, x0 + bj]
                        v = field[y, x0 + bj]
                        acc += u.real * v.real + u.imag * v.imag
                    out[oy[p] + i, ox[p] + j] += scale * acc


@numba.njit(cache=True, fastmath=False)
def _accumulate_windows_rows(field0, row0_0, field, row0_1, oy, ox, n_sub, b, scale, out):  # pragma: no cover - compiled
    """:func:`_accumulate_windows` with the window rows of ``field0`` at ``row0_0[p]`` and those
    of ``field`` at ``row0_1[p]`` (e.g. a compact reference field and a full ``N x N`` plane):
    the same operations on every pixel in the same order, hence the same numbers, ~3.7x faster
    (row slices: contiguous inner loops without per-element index arithmetic)."""
    for p in range(row0_0.size):
        c0 = ox[p] * b
        c1 = (ox[p] + n_sub) * b
        for i in range(n_sub):
            orow = out[oy[p] + i, ox[p]:ox[p] + n_sub]
            for bi in range(b):
                f0 = field0[row0_0[p] + i * b + bi, c0:c1]
                f1 = field[row0_1[p] + i * b + bi, c0:c1]
                if b == 2:
                    for j in range(n_sub):
                        u0 = f0[2 * j]
                        v0 = f1[2 * j]
                        u1 = f0[2 * j + 1]
                        v1 = f1[2 * j + 1]
                        acc = 0.0
                        acc += u0.real * v0.real + u0.imag * v0.imag
                        acc += u1.real * v1.real + u1.imag * v1.imag
                        orow[j] += scale * acc
                else:
                    for j in range(n_sub):
                        acc = 0.0
                        for bj in range(b):
                            u = f0[j * b + bj]
                            v = f1[j * b + bj]
                            acc += u.real * v.real + u.imag * v.imag
                        orow[j] += scale * acc


def bin_sum(a: np.ndarray, b: int) -> np.ndarray:
    """Sum of ``b x b`` blocks of a 2D array whose sides are multiples of ``b``."""
    n0, n1 = a.shape
    return a.reshape(n0 // b, b, n1 // b, b).sum(axis=(1, 3))


class IntensityWFS:
    """Base of the sensors that measure normalised intensities (pyramid, Zernike).

    Subclasses call :meth:`_init_geometry` (pupil sampling and binning), set
    ``detector_shape`` and ``pupil_origins`` (top-left detector pixel of each pupil image),
    implement :meth:`image`, then call :meth:`_init_signals`.
    """

    pupil = None
    wavelength_m: float
    n_subap: int
    n_px: int
    bin: int
    detector_shape: tuple
    pupil_origins: np.ndarray

    # ------------------------------------------------------------------ geometry
    def _init_geometry(self, pupil, wavelength_m: float, n_subap: int) -> int:
        """The sampling every sensor shares: ``n_subap`` detector pixels across a pupil image,
        each ``bin x bin`` pupil pixels; the pupil's amplitude transmission (float64) and the
        incident flux. Returns ``n_px``."""
        n = int(pupil.n_px)
        if n % n_subap:
            raise ValueError(f"n_subap={n_subap} must divide the pupil sampling n_px={n}")
        self.pupil = pupil
        self.n_px = n
        self.n_subap = int(n_subap)
        self.bin = n // self.n_subap
        self.wavelength_m = float(wavelength_m)
        self._transmission = np.asarray(pupil.transmission, dtype=np.float64)
        self._flux = float(np.sum(self._transmission ** 2))
        return n

    def _init_signals(self, valid_threshold: float) -> None:
        b = self.bin
        t2 = np.asarray(self.pupil.transmission, dtype=np.float64).reshape(self.n_px, self.n_px) ** 2
        #: Fraction of a fully illuminated subaperture's intensity transmission, (n_subap, n_subap).
        self.subaperture_illumination = bin_sum(t2, b) / (b * b)
        self.valid_subapertures = self.subaperture_illumination >= valid_threshold
        if not self.valid_subapertures.any():
            raise ValueError(f"valid_threshold={valid_threshold}: no valid subaperture")
        self.valid_threshold = float(valid_threshold)
        ny, nx = self.detector_shape
        vy, vx = np.nonzero(self.valid_subapertures)
        idx = []
        for oy, ox in self.pupil_origins:
            idx.append((vy + oy) * nx + (vx + ox))
        self.valid_index = np.concatenate(idx).astype(np.intp)
        if np.unique(self.valid_index).size != self.valid_index.size:
            raise ValueError("pupil images overlap on the detector")
        self.valid_index.setflags(write=False)
        self._norm = np.float32(self.valid_index.size)
        self.set_reference(None)

    @property
    def n_signals(self) -> int:
        """Length of the signal vector (valid pixels of all pupil images)."""
        return int(self.valid_index.size)

    @property
    def n_pupils(self) -> int:
        return int(len(self.pupil_origins))

    @property
    def valid(self) -> np.ndarray:
        """Boolean mask of the valid detector pixels, shape ``detector_shape``."""
        m = np.zeros(self.detector_shape, dtype=bool)
        m.ravel()[self.valid_index] = True
        return m

    @property
    def reference(self) -> np.ndarray:
        """Reference image (noiseless, flat wavefront unless :meth:`set_reference` changed it)."""
        return self._reference_image

    @property
    def reference_signal(self) -> np.ndarray:
        """Normalised valid intensities of the reference (what :meth:`signal` subtracts)."""
        return self._reference_signal

    def set_reference(self, opd_m: np.ndarray | None = None) -> None:
        """Take the reference image at ``opd_m`` (None: flat wavefront, zero NCPA)."""
        if opd_m is None:
            opd_m = np.zeros(self.n_px * self.n_px)
        ref = self.image(opd_m)
        ref.setflags(write=False)
        self._reference_image = ref
        self._reference_signal = np.zeros(self.n_signals, dtype=np.float32)
        # the signal reference comes from the same (windowed) computation as the loop's frames
        r = self._normalised(self.image(opd_m, windows_only=True))
        r.setflags(write=False)
        self._reference_signal = r

    # ------------------------------------------------------------------ signals
    def _normalised(self, img: np.ndarray) -> np.ndarray:
        v = np.take(np.ravel(img), self.valid_index).astype(np.float32, copy=False)
        tot = float(v.sum(dtype=np.float64))
        if tot > 0.0:
            v = v * np.float32(self._norm / tot)
        else:  # no light measured (only at absurdly low flux): no information
            v = np.zeros_like(v)
        return v

    def signal(self, img: np.ndarray) -> np.ndarray:
        """Normalised valid intensities minus the reference's, float32 (n_signals,)."""
        v = self._normalised(img)
        v -= self._reference_signal
        return v

    def measure(self, opd_m: np.ndarray) -> np.ndarray:
        """Noiseless signal of a wavefront: ``signal(image(opd_m, windows_only=True))``."""
        return self.signal(self.image(opd_m, windows_only=True))

    def image(self, opd_m: np.ndarray, windows_only: bool = False) -> np.ndarray:  # pragma: no cover
        """Noiseless detector frame. ``windows_only=True`` may skip the pixels outside the
        pupil-image windows (they come out 0): the signal, which reads only valid pixels inside
        the windows, is the same, for less work (the frame loop and the calibrations use it)."""
        raise NotImplementedError

    def _check_opd(self, opd_m: np.ndarray) -> np.ndarray:
        opd = np.asarray(opd_m)
        if opd.size != self.n_px * self.n_px:
            raise ValueError(f"opd_m has {opd.size} values, expected {self.n_px}**2 (flat pupil grid)")
        return np.ravel(opd)
