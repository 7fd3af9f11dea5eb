"""The PIAA-Nuller 7-fiber IFU: fiber modes, PIAA remapping and coupling (SPEC section 6).

Geometry and conventions
------------------------
* 7 single-mode fibers: index 0 on the star, 1-6 on a hexagon at ``fiber_separation_lod``
  lambda0/D (fixed on the sky), position angles ``fiber_angle_offset_deg + 60 (k-1)`` deg
  measured from the pupil x axis towards y. At wavelength lambda an outer fiber is at
  ``s = fiber_separation_lod * lambda0 / lambda`` [lambda/D].
* Sign convention: a source at sky offset ``alpha`` (unit vector ``u``, separation ``s``
  lambda/D) has the input-pupil phase ``+2 pi s (u . x) / D``; hcipy's Fraunhofer
  propagator puts it at focal position ``+alpha f``. The fiber mode at ``alpha`` seen in the
  (output) pupil plane is ``M(x) = G(|x|) exp(+2i pi s (u . x) / D)``, ``G(r) = exp(-(r/w)**2)``.
* Coupling of a field E into fiber k: ``eta_k = |<E, M_k>|**2 / (||E||**2 ||M_k||**2)`` with
  ``<a, b> = int a conj(b) d^2x`` over the output pupil plane and ``||M_k||**2 = pi w**2 / 2``
  over the whole plane.
* ``phase_rad`` arrays are the residual phase [rad] in the INPUT pupil (the ``pupil.grid``
  pixels, flattened ``n_px * n_px``) at each science wavelength.

How the coupling is computed (fast path)
----------------------------------------
The PIAA maps the input point ``x_in`` to ``x_out`` (``design.PiaanDesign``) and the output
field is ``E_out(x_out) = sqrt(c) A(r_out) T(x_in) exp(i phi(x_in))``. Changing variables
(``d^2x_out = d^2x_in / (c A**2)``), the overlap is an integral over the INPUT pupil,

    <E_out, M_k> = int T(x_in) exp(i phi(x_in)) conj(M_k(x_out(x_in))) / (sqrt(c) A(r_out)) d^2x_in,

so each fiber is a fixed weight vector on the input pupil pixels: its entries are the
integral over the pixel (``supersampling**2`` sub-points, exact aperture T) of the
back-remapped mode. The planet (input tilt ``exp(+2i pi s_p (u_k . x_in) / D)``) folds into
a modified weight vector, exactly (the off-axis distortion of the PIAA is included). A frame
is then ``z = exp(i phi)`` on the illuminated pixels and one (13 x n_pix) complex64
matrix-vector product per wavelength. ``||E||**2`` is the input flux (a phase does not change
it; energy is conserved by the remapping), computed once as the exact aperture area.

Output-plane and long-exposure paths (used by the Fourier model)
-----------------------------------------------------------
``output_field(phase_rad)`` builds the remapped field on the output grid (each output pixel
is the pixel average of ``sqrt(c) A T exp(i phi(x_in))``, ``exp(i phi)`` bilinearly
interpolated from the input pixels) and ``couple_field(E_out)`` couples any output-plane
field into the 7 fibers (and the planet version of that field into the outer ones); it
agrees with ``couple`` to ~5e-3 on couplings ~0.5 and ~3 % (+2e-6) on leaks at 64 px.
``couple_long_exposure(D)`` gives the long-exposure coupling of a stationary Gaussian
residual phase of structure function ``D`` directly, ``<|<E,M>|**2> = sum_jj' C_j conj(C_j')
exp(-D(x_j - x_j')/2)`` with the input-plane weights ``C`` (``overlap_weights``), by FFT.

``couple`` reuses internal buffers: one ``PiaanIFU`` must not be called from several threads.
"""
from __future__ import annotations

import time
from typing import Callable, Optional, Sequence, Tuple

import hcipy
import numba
import numpy as np
import scipy.sparse

from ..config import SCIENCE_WAVELENGTHS_M, PiaanConfig
from ..optics.pupil import VLT_OBSTRUCTION_M, Pupil, make_pupil
from .design import PiaanDesign, solve_design

N_FIBERS = 7
_N_OUTER = 6
_BATCH_CHUNK = 32   # frames per chunk of the batch path
#: rows of the 13 overlap rows held by the per-frame kernel: star into fibers 1-3 and planet at
#: fibers 1-3; the rows of fibers 4-6 are their complex conjugates (opposite fibers), row 0 is real
_HALF_ROWS = (1, 2, 3, 7, 8, 9)


@numba.njit(cache=True, fastmath=True)
def _couple_half(c, s, a0, A, B, out):  # pragma: no cover - compiled
    """Overlaps of one frame from the compact weights (float64 accumulation).

    ``c, s`` (nw, n) float32: cos and sin of the phase on the illuminated pixels; ``a0`` (nw, n):
    the real weights of row 0; ``A + iB`` (nw, 6, n): the weights of rows ``_HALF_ROWS``.
    With ``P = sum A c``, ``Q = sum B s``, ``R = sum A s``, ``S = sum B c``, row r is
    ``(P - Q) + i (R + S)`` and its conjugate-weight row r + 3 is ``(P + Q) + i (R - S)``.
    ``out`` (nw, 13, 2): real and imaginary parts.
    """
    nw, n = c.shape
    for w in range(nw):
        y0r = 0.0
        y0i = 0.0
        for j in range(n):
            y0r += a0[w, j] * c[w, j]
            y0i += a0[w, j] * s[w, j]
        out[w, 0, 0] = y0r
        out[w, 0, 1] = y0i
        for r in range(6):
            P = 0.0
            Q = 0.0
            R = 0.0
            S = 0.0
            for j in range(n):
                a = A[w, r, j]
                b = B[w, r, j]
                cj = c[w, j]
                sj = s[w, j]
                P += a * cj
                Q += b * sj
                R += a * sj
                S += b * cj
            row = 1 + r if r < 3 else 4 + r
            out[w, row, 0] = P - Q
            out[w, row, 1] = R + S
            out[w, row + 3, 0] = P + Q
            out[w, row + 3, 1] = R - S


class PiaanIFU:
    """PIAA-Nuller fiber IFU: instantaneous coupling of star and planet into the 7 fibers.

    Parameters
    ----------
    pupil : Pupil
        The input pupil (``ristretto_grid.optics.pupil``); its grid defines the
        ``phase_rad`` sampling.
    wavelengths_m : sequence of float
        Science wavelengths [m].
    n_nulls, null_positions_lod, gaussian_width : design parameters (``design.solve_design``):
        nulls of the star overlap [lambda/D], fiber-mode width in units of the pupil radius.
    fiber_separation_lod : float
        Outer-fiber separation in lambda0/D.
    lambda0_m : float
        Wavelength at which ``fiber_separation_lod`` (and ``planet_separation_lod``) is given.
    planet_separation_lod : float or None
        None: the planet is centred on each outer fiber in turn; else it sits at this
        separation [lambda0/D] along each outer fiber's direction.
    apodize : bool
        False removes the PIAA (identity map, uniform amplitude): plain pupil into Gaussian
        fibers of width ``gaussian_width``.
    fiber_angle_offset_deg : float
        Position angle of fiber 1 from the pupil x axis [deg].
    aperture : callable or None
        hcipy field generator of the input-pupil transmission (evaluated at sub-pixel points);
        None recognises it from ``pupil`` (VLT with or without spiders, circular).
    obstruction_m : float or None
        Central-obstruction diameter the PIAA removes [m]; None: from the recognised pupil.
    supersampling : int
        Sub-points per pixel side for the pixel integrals of the fiber weights.
    output_px : int or None
        Pixels across the output-plane grid of ``output_field``/``couple_field`` (default: as
        the input pupil).
    """

    def __init__(self, pupil: Pupil, wavelengths_m: Sequence[float] = tuple(SCIENCE_WAVELENGTHS_M),
                 n_nulls: int = 3, null_positions_lod: Sequence[float] = (1.8, 2.05, 2.35),
                 gaussian_width: float = 1.0, fiber_separation_lod: float = 2.0,
                 lambda0_m: float = 730e-9, planet_separation_lod: Optional[float] = None, *,
                 apodize: bool = True, fiber_angle_offset_deg: float = 0.0,
                 aperture: Optional[Callable] = None, obstruction_m: Optional[float] = None,
                 supersampling: int = 8, output_px: Optional[int] = None):
        self.pupil = pupil
        self.wavelengths_m = np.asarray(wavelengths_m, dtype=float)
        if self.wavelengths_m.ndim != 1 or self.wavelengths_m.size == 0 or np.any(self.wavelengths_m <= 0):
            raise ValueError(f"wavelengths_m={wavelengths_m}: need a 1-D list of positive wavelengths")
        self.lambda0_m = float(lambda0_m)
        self.fiber_separation_lod = float(fiber_separation_lod)
        self.planet_separation_lod = None if planet_separation_lod is None else float(planet_separation_lod)
        self.supersampling = int(supersampling)
        if self.supersampling < 1:
            raise ValueError("supersampling must be >= 1")
        self.diameter_m = float(pupil.diameter_m)
        self.n_px = int(pupil.n_px)
        self._output_px = int(output_px) if output_px is not None else self.n_px

        gen, obs = (aperture, obstruction_m) if aperture is not None else _recognise_aperture(pupil)
        if obstruction_m is not None:
            obs = float(obstruction_m)
        self._aperture = gen
        self.obstruction_m = float(obs)
        self.design: PiaanDesign = solve_design(self.diameter_m, self.obstruction_m, n_nulls,
                                                null_positions_lod, gaussian_width, apodize=apodize)

        angles = float(fiber_angle_offset_deg) + 60.0 * np.arange(_N_OUTER)
        self.fiber_angles_deg = np.concatenate([[np.nan], angles])
        th = np.radians(angles)
        self._u = np.stack([np.cos(th), np.sin(th)], axis=1)               # (6, 2)
        # separations [lambda/D at each wavelength]
        self.fiber_separation_at_lod = self.fiber_separation_lod * self.lambda0_m / self.wavelengths_m
        psep = self.fiber_separation_lod if self.planet_separation_lod is None else self.planet_separation_lod
        self.planet_separation_at_lod = psep * self.lambda0_m / self.wavelengths_m

        self._build_input_weights()
        self._out = None   # output-plane operators, built on first use of output_field/couple_field

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_config(cls, piaan: PiaanConfig, pupil: Pupil, **kwargs) -> "PiaanIFU":
        """Build from the ``piaan`` block of a run config.

        ``enabled`` and ``decimation`` are the loop's business and are ignored here; extra
        keyword arguments go to the constructor.
        """
        sec = piaan
        return cls(pupil, wavelengths_m=list(sec.wavelengths_m), n_nulls=int(sec.n_nulls),
                   null_positions_lod=list(sec.null_positions_lod),
                   gaussian_width=float(sec.gaussian_width),
                   fiber_separation_lod=float(sec.fiber_separation_lod),
                   lambda0_m=float(sec.lambda0_m),
                   planet_separation_lod=sec.planet_separation_lod, **kwargs)

    def _subpoints(self, grid_x, grid_y, pixel_m):
        ss = self.supersampling
        off = ((np.arange(ss) + 0.5) / ss - 0.5) * pixel_m
        ox, oy = np.meshgrid(off, off)
        return (grid_x[:, None] + ox.ravel()[None, :]).ravel(), (grid_y[:, None] + oy.ravel()[None, :]).ravel()

    def _build_input_weights(self):
        d = self.design
        grid = self.pupil.grid
        t_pix = np.asarray(self.pupil.transmission, dtype=float)
        self._idx = np.flatnonzero(t_pix > 0).astype(np.intp)
        n = self._idx.size
        nw = self.wavelengths_m.size
        cmat = np.zeros((nw, 2 * N_FIBERS - 1, n), dtype=np.complex128)
        flux = 0.0
        gx, gy = np.asarray(grid.x)[self._idx], np.asarray(grid.y)[self._idx]
        chunk = max(1, (1 << 18) // self.supersampling ** 2)     # pixels per chunk (memory)
        for i0 in range(0, n, chunk):
            sl = slice(i0, min(n, i0 + chunk))
            flux += self._input_weights_chunk(gx[sl], gy[sl], cmat[:, :, sl])
        self.input_flux_m2 = float(flux)
        self._norm = 1.0 / (self.input_flux_m2 * d.mode_norm_m2)
        y = cmat.sum(axis=2)
        self._flat = self._to_rho(np.abs(y) ** 2 * self._norm)
        self._c64 = np.ascontiguousarray(cmat.astype(np.complex64))       # (nw, 13, n)
        self._c64.setflags(write=False)
        # the per-frame kernel's compact copy of the same float32 weights (_couple_half): row 0 is
        # real and rows 4-6, 10-12 are the conjugates of rows 1-3, 7-9 (opposite fibers), so 13
        # floats per pixel and wavelength instead of 26 (half the bytes read per frame)
        half = self._c64[:, list(_HALF_ROWS), :]
        if not (np.array_equal(self._c64[:, [4, 5, 6, 10, 11, 12], :], np.conj(half))
                and not np.any(self._c64[:, 0, :].imag)):
            raise AssertionError("PIAAN weights: the opposite-fiber rows are not conjugates")
        self._a0 = np.ascontiguousarray(self._c64[:, 0, :].real)
        self._A = np.ascontiguousarray(half.real)
        self._B = np.ascontiguousarray(half.imag)
        self._g = np.empty((nw, n), dtype=np.float32)
        self._cos = np.empty((nw, n), dtype=np.float32)
        self._sin = np.empty((nw, n), dtype=np.float32)
        self._y = np.empty((nw, 2 * N_FIBERS - 1, 2))

    def _input_weights_chunk(self, gx, gy, out):
        """Fill ``out`` (nw, 13, len(gx)) with the pixel integrals of the back-remapped modes
        (rows: star into fibers 0-6, planet at fiber k into fiber k); return the chunk's flux."""
        d = self.design
        ss2 = self.supersampling ** 2
        npix = gx.size
        dA = self.pupil.pixel_m ** 2
        x_in, y_in = self._subpoints(gx, gy, self.pupil.pixel_m)
        t_sub = self._evaluate_aperture(x_in, y_in)
        x_out, y_out = d.remap_in_to_out(x_in, y_in)
        lit = (t_sub > 0) & (np.hypot(x_in, y_in) <= d.radius_m)    # the PIAA takes the pupil disc
        t_sub = np.where(lit, t_sub, 0.0)
        r_out = np.hypot(x_out[lit], y_out[lit])
        wt = np.zeros_like(t_sub)
        wt[lit] = t_sub[lit] * d.fiber_mode(r_out) / (np.sqrt(d.jacobian_c) * d.amplitude(r_out)) * (dA / ss2)
        out[:, 0, :] = wt.reshape(npix, ss2).sum(1)[None, :]
        k2 = 2 * np.pi / self.diameter_m
        wt32 = wt.astype(np.float32)

        def pix_sum(ph):   # sum over each pixel's sub-points of wt exp(i ph) (float32 cos/sin, |ph| < ~10 rad)
            c = (wt32 * np.cos(ph, dtype=np.float32)).reshape(npix, ss2).sum(1, dtype=np.float64)
            s = (wt32 * np.sin(ph, dtype=np.float32)).reshape(npix, ss2).sum(1, dtype=np.float64)
            return c + 1j * s

        for k in range(3):          # fibers k+1 and k+4 are opposite: conjugate weights
            proj_out = x_out * self._u[k, 0] + y_out * self._u[k, 1]
            proj_in = x_in * self._u[k, 0] + y_in * self._u[k, 1]
            for iw in range(out.shape[0]):
                ph_star = k2 * self.fiber_separation_at_lod[iw] * proj_out
                star = pix_sum(-ph_star)
                ph_pl = k2 * self.planet_separation_at_lod[iw] * proj_in - ph_star
                planet = pix_sum(ph_pl)
                out[iw, 1 + k] = star
                out[iw, 4 + k] = star.conj()
                out[iw, 7 + k] = planet
                out[iw, 10 + k] = planet.conj()
        return float(np.sum(t_sub ** 2) * dA / ss2)

    def _evaluate_aperture(self, x, y):
        if self._aperture is None:
            return _bilinear_image(self.pupil, x, y)
        out = np.empty(x.size)
        chunk = 1 << 20
        for i in range(0, x.size, chunk):
            sub = hcipy.CartesianGrid(hcipy.UnstructuredCoords([x[i:i + chunk], y[i:i + chunk]]))
            out[i:i + chunk] = np.asarray(self._aperture(sub), dtype=float)
        return out

    # ------------------------------------------------------------------ public API
    @property
    def n_wavelengths(self) -> int:
        return int(self.wavelengths_m.size)

    @property
    def illuminated_indices(self) -> np.ndarray:
        """Indices (into the flattened input grid) of the pixels the coupling uses (T > 0)."""
        return self._idx

    def overlap_weights(self) -> np.ndarray:
        """Input-plane fiber weights ``C`` (complex64, shape (n_wl, 13, n_illuminated)).

        ``<E_out, M>`` of row m is ``sum_j C[w, m, j] exp(i phi_j)`` over
        ``illuminated_indices``; rows 0-6 are the star into fibers 0-6, rows 7-12 the planet
        at outer fiber 1-6 into that fiber. Coupling = ``|.|**2 * coupling_norm``. Read-only.
        """
        return self._c64

    @property
    def coupling_norm(self) -> float:
        """``1 / (||E||**2 ||M||**2)`` [m^-4]: ``||E||**2`` is the input flux [m^2]."""
        return self._norm

    def flat_coupling(self) -> Tuple[np.ndarray, np.ndarray]:
        """``(rho_star, rho_planet)``, each (7, n_wl), for a flat wavefront (float64 weights)."""
        return self._flat[0].copy(), self._flat[1].copy()

    def couple(self, phase_rad: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Instantaneous coupling of the star and the planet for a residual phase.

        Parameters
        ----------
        phase_rad : array, shape (n_wl, n_px*n_px) or (n_batch, n_wl, n_px*n_px)
            Residual phase [rad] in the input pupil at each science wavelength (values outside
            the illuminated pixels are ignored).

        Returns
        -------
        rho_star, rho_planet : arrays (7, n_wl) (or (n_batch, 7, n_wl))
            Star into each fiber (0 central, 1-6 outer); planet centred on (or at the
            configured separation along) outer fiber k into fiber k (index 0 NaN).
        """
        ph = np.asarray(phase_rad)
        nw = self.n_wavelengths
        npx = self.n_px * self.n_px
        if ph.shape[-2:] != (nw, npx) or ph.ndim not in (2, 3):
            raise ValueError(f"phase_rad shape {ph.shape}: expected (n_wl={nw}, {npx}) or (n_batch, {nw}, {npx})")
        if ph.ndim == 2:
            if ph.dtype == np.float32:
                np.take(ph, self._idx, axis=1, out=self._g)
                g = self._g
            else:
                g = ph[:, self._idx]
            np.cos(g, out=self._cos, dtype=np.float32, casting="same_kind")
            np.sin(g, out=self._sin, dtype=np.float32, casting="same_kind")
            y = self._y                                                     # (nw, 13, re/im)
            _couple_half(self._cos, self._sin, self._a0, self._A, self._B, y)
            p = (y[..., 0] ** 2 + y[..., 1] ** 2) * self._norm
            return self._to_rho(p)
        y = np.empty((ph.shape[0], nw, 2 * N_FIBERS - 1), dtype=np.complex64)
        for b0 in range(0, ph.shape[0], _BATCH_CHUNK):          # bounded temporaries
            g = ph[b0:b0 + _BATCH_CHUNK][:, :, self._idx]
            z = np.empty(g.shape, dtype=np.complex64)
            zr = z.view(np.float32).reshape(g.shape + (2,))
            np.cos(g, out=zr[..., 0], dtype=np.float32, casting="same_kind")
            np.sin(g, out=zr[..., 1], dtype=np.float32, casting="same_kind")
            for iw in range(nw):
                np.matmul(z[:, iw, :], self._c64[iw].T, out=y[b0:b0 + g.shape[0], iw, :])
        p = (y.real.astype(np.float64) ** 2 + y.imag.astype(np.float64) ** 2) * self._norm
        return self._to_rho(p)

    def _to_rho(self, p):
        """(..., nw, 13) coupling -> rho_star, rho_planet (..., 7, nw)."""
        p = np.swapaxes(p, -1, -2)
        rho_star = np.ascontiguousarray(p[..., :N_FIBERS, :])
        rho_planet = np.empty_like(rho_star)
        rho_planet[..., 0, :] = np.nan
        rho_planet[..., 1:, :] = p[..., N_FIBERS:, :]
        return rho_star, rho_planet

    def couple_long_exposure(self, structure_function) -> Tuple[np.ndarray, np.ndarray]:
        """Long-exposure coupling for a stationary Gaussian residual phase (Fourier-model path).

        ``<|<E, M>|**2> = sum_jj' C_j conj(C_j') exp(-D(x_j - x_j') / 2)`` with ``C`` the
        input-plane fiber weights (``overlap_weights``) and ``D`` the phase structure
        function [rad^2] at each wavelength; evaluated with FFT autocorrelations of ``C``.

        Parameters
        ----------
        structure_function : callable or array
            ``f(dx_m, dy_m, wavelength_m) -> D`` (vectorised over the lag arrays), or an array
            (n_wl, 2 n_px - 1, 2 n_px - 1) on the lags ``(k - n_px + 1) * pixel_m`` (axis -2 is
            y, axis -1 is x, as the flattened pupil grid).

        Returns
        -------
        rho_star, rho_planet : (7, n_wl) as in ``couple``.
        """
        n = self.n_px
        nw = self.n_wavelengths
        nfft = 2 * n
        lag = (np.arange(2 * n - 1) - (n - 1)) * self.pupil.pixel_m
        if callable(structure_function):
            lx, ly = np.meshgrid(lag, lag)
            dfun = np.stack([np.asarray(structure_function(lx, ly, lam), dtype=float)
                             * np.ones_like(lx) for lam in self.wavelengths_m])
        else:
            dfun = np.asarray(structure_function, dtype=float)
            if dfun.shape != (nw, 2 * n - 1, 2 * n - 1):
                raise ValueError(f"structure_function shape {dfun.shape}: expected {(nw, 2 * n - 1, 2 * n - 1)}")
        gamma = np.exp(-0.5 * dfun)
        # lag k (index k + n - 1 of gamma) sits at index k mod nfft of the autocorrelation
        kk = np.arange(2 * n - 1) - (n - 1)
        rows = kk % nfft
        p = np.empty((nw, 2 * N_FIBERS - 1))
        full = np.zeros((2 * N_FIBERS - 1, n * n), dtype=np.complex128)
        for iw in range(nw):
            full[:, self._idx] = self._c64[iw]
            f = np.fft.fft2(full.reshape(-1, n, n), s=(nfft, nfft))
            acf = np.fft.ifft2(np.abs(f) ** 2)[:, rows[:, None], rows[None, :]]
            p[iw] = np.real(np.sum(acf * gamma[iw][None], axis=(1, 2)))
        return self._to_rho(p * self._norm)

    # ------------------------------------------------------------------ output plane
    @property
    def output_grid(self) -> hcipy.CartesianGrid:
        """hcipy grid of the PIAA output pupil plane (``output_px`` across ``diameter_m``)."""
        return self._output_operators()["grid"]

    @property
    def output_flux_m2(self) -> float:
        """Flux of the remapped beam on the output grid, ``int c A**2 T(x_in)**2`` [m^2] (exact
        pixel integrals; equals ``input_flux_m2`` by energy conservation)."""
        return self._output_operators()["flux"]

    def output_amplitude(self) -> np.ndarray:
        """Pixel-averaged output amplitude ``sqrt(c) A(r_out) T(x_in(x_out))`` on the output grid."""
        return self._output_operators()["amp"].copy()

    def output_field(self, phase_rad: np.ndarray) -> np.ndarray:
        """Remapped star field on the output grid, shape (..., n_wl, output_px**2), complex128.

        Each output pixel is the pixel average of ``sqrt(c) A(r_out) T(x_in) exp(i phi(x_in))``
        over ``supersampling**2`` sub-points, with ``exp(i phi)`` bilinearly interpolated from
        the illuminated input pixels at ``x_in(sub-point)`` (a precomputed sparse matrix).
        """
        op = self._output_operators()
        ph = np.asarray(phase_rad, dtype=float)
        z = np.exp(1j * ph[..., self._idx])                           # (..., nw, n_in)
        flat = z.reshape(-1, z.shape[-1])
        zo = (op["interp"] @ flat.T).T                                # (.., n_sup)
        out = np.zeros(flat.shape[:-1] + (op["amp"].size,), dtype=np.complex128)
        out[:, op["support"]] = zo
        return out.reshape(z.shape[:-1] + (op["amp"].size,))

    def couple_field(self, e_out: np.ndarray, energy_m2: Optional[np.ndarray] = None
                     ) -> Tuple[np.ndarray, np.ndarray]:
        """Coupling of an output-plane field into the fibers.

        Parameters
        ----------
        e_out : complex array (..., n_wl, output_px**2)
            Star field on ``output_grid``; the planet field is taken as ``e_out`` times the
            remapped planet tilt (so ``e_out`` is the residual field, as in ``couple``).
        energy_m2 : array or float, optional
            ``||E||**2`` [m^2] (broadcast against (..., n_wl)); default ``sum |E|**2 dA``.
            For a phase-only residual pass ``ifu.output_flux_m2`` (exact aperture area).

        Returns
        -------
        rho_star, rho_planet : (..., 7, n_wl) as in ``couple``.
        """
        op = self._output_operators()
        e = np.asarray(e_out)
        if e.shape[-2:] != (self.n_wavelengths, op["amp"].size):
            raise ValueError(f"e_out shape {e.shape}: expected (..., {self.n_wavelengths}, {op['amp'].size})")
        es = e[..., op["support"]]                                     # (..., nw, n_sup)
        y = np.einsum("...wn,wmn->...wm", es, op["modes"])             # (..., nw, 13)
        if energy_m2 is None:
            energy = np.sum(np.abs(e) ** 2, axis=-1) * op["dA"]
        else:
            energy = np.broadcast_to(np.asarray(energy_m2, dtype=float), e.shape[:-1])
        p = np.abs(y) ** 2 / (energy[..., None] * self.design.mode_norm_m2)
        return self._to_rho(p)

    def _output_operators(self):
        if self._out is not None:
            return self._out
        d = self.design
        n_o = self._output_px
        grid = hcipy.make_pupil_grid(n_o, self.diameter_m)
        h = self.diameter_m / n_o
        dA = h * h
        gx, gy = np.asarray(grid.x), np.asarray(grid.y)
        cand = np.flatnonzero(np.hypot(gx, gy) <= 0.5 * self.diameter_m + h)
        ss2 = self.supersampling ** 2
        xo, yo = self._subpoints(gx[cand], gy[cand], h)
        xi, yi = d.remap_out_to_in(xo, yo)
        a_sub = np.sqrt(d.jacobian_c) * d.amplitude(np.hypot(xo, yo)) * self._evaluate_aperture(xi, yi)
        a_pix = a_sub.reshape(-1, ss2).mean(1)
        amp = np.zeros(grid.size)
        amp[cand] = a_pix
        flux = float(np.sum(a_sub ** 2) * dA / ss2)
        keep = a_pix > 0
        support = cand[keep]
        a_sub_k = a_sub.reshape(-1, ss2)[keep]
        xs, ys = xi.reshape(-1, ss2)[keep], yi.reshape(-1, ss2)[keep]
        # modes on the support (pixel centres) and planet phasors (pixel-averaged)
        xc, yc = gx[support], gy[support]
        rc = np.hypot(xc, yc)
        nw = self.n_wavelengths
        modes = np.zeros((nw, 2 * N_FIBERS - 1, support.size), dtype=np.complex128)
        g = d.fiber_mode(rc) * dA
        k2 = 2 * np.pi / self.diameter_m
        asum = a_sub_k.sum(1)
        for iw in range(nw):
            modes[iw, 0] = g
            for k in range(_N_OUTER):
                ph = k2 * self.fiber_separation_at_lod[iw] * (xc * self._u[k, 0] + yc * self._u[k, 1])
                conj_mode = g * np.exp(-1j * ph)
                modes[iw, 1 + k] = conj_mode
                tilt = k2 * self.planet_separation_at_lod[iw] * (xs * self._u[k, 0] + ys * self._u[k, 1])
                phasor = (a_sub_k * np.exp(1j * tilt)).sum(1) / asum
                modes[iw, 7 + k] = conj_mode * phasor
        # output pixel field = pixel average of sqrt(c) A T exp(i phi(x_in)), exp(i phi)
        # bilinearly interpolated from the illuminated input pixels at each sub-point
        interp = _bilinear_matrix(self.pupil, self._idx, xs.ravel(), ys.ravel(),
                                  row_weights=a_sub_k.ravel() / ss2, n_rows=support.size,
                                  rows=np.repeat(np.arange(support.size), ss2))
        self._out = {"grid": grid, "amp": amp, "flux": flux, "support": support, "modes": modes,
                     "interp": interp, "dA": dA}
        return self._out


# ---------------------------------------------------------------------- helpers
def _recognise_aperture(pupil: Pupil):
    """(generator, obstruction diameter) of a pupil made by ``optics.pupil``, or (None, guess)."""
    t = np.asarray(pupil.transmission)
    diameter = pupil.diameter_m
    cands = []
    if np.any(np.asarray(pupil.segments)):
        for spiders in (True, False):
            gen = hcipy.make_vlt_aperture(normalized=False, telescope="ut3", with_spiders=spiders)
            cands.append((gen, VLT_OBSTRUCTION_M))
    else:
        area = float(np.sum(t)) * pupil.pixel_m ** 2
        r_o2 = max(0.0, (0.25 * diameter ** 2) - area / np.pi)
        obs = 2 * np.sqrt(r_o2)
        if obs < 0.02 * diameter:
            cands.append((hcipy.make_circular_aperture(diameter), 0.0))
        else:
            # snap to the obstruction that reproduces the pupil exactly (area estimate +- 1 px)
            for o in np.linspace(obs - pupil.pixel_m, obs + pupil.pixel_m, 41):
                cands.append((hcipy.make_obstructed_circular_aperture(diameter, o / diameter), float(o)))
    best, err = None, np.inf
    for gen, obs in cands:
        e = float(np.max(np.abs(np.asarray(hcipy.evaluate_supersampled(gen, pupil.grid, 4)) - t)))
        if e < err:
            best, err = (gen, obs), e
    if err < 1e-6:
        return best
    # unknown pupil: interpolate its transmission (less accurate sub-pixel integrals)
    obs = best[1] if best is not None else 0.0
    return None, obs


def _bilinear_weights(pupil: Pupil, x, y):
    """Corner indices (n, 4) and bilinear weights (n, 4) on the pupil grid (-1 outside)."""
    n = pupil.n_px
    h = pupil.pixel_m
    x0 = float(np.asarray(pupil.grid.x)[0])
    y0 = float(np.asarray(pupil.grid.y)[0])
    fx = (np.asarray(x) - x0) / h
    fy = (np.asarray(y) - y0) / h
    ix = np.floor(fx).astype(int)
    iy = np.floor(fy).astype(int)
    tx = fx - ix
    ty = fy - iy
    idx = np.empty((fx.size, 4), dtype=np.int64)
    w = np.empty((fx.size, 4))
    for c, (dx, dy) in enumerate(((0, 0), (1, 0), (0, 1), (1, 1))):
        jx, jy = ix + dx, iy + dy
        ok = (jx >= 0) & (jx < n) & (jy >= 0) & (jy < n)
        idx[:, c] = np.where(ok, jy * n + jx, -1)
        w[:, c] = np.where(ok, (tx if dx else 1 - tx) * (ty if dy else 1 - ty), 0.0)
    return idx, w


def _bilinear_image(pupil: Pupil, x, y):
    idx, w = _bilinear_weights(pupil, x, y)
    t = np.asarray(pupil.transmission)
    return np.sum(np.where(idx >= 0, t[np.maximum(idx, 0)], 0.0) * w, axis=1)


def _bilinear_matrix(pupil: Pupil, valid_idx, x, y, row_weights=None, n_rows=None, rows=None):
    """Sparse bilinear interpolation from the valid input pixels (weights renormalised over
    valid corners; nearest valid pixel where no corner is valid) at the points (x, y).

    Point i contributes ``row_weights[i]`` times its interpolation weights to row ``rows[i]``
    (default: one row per point, weight 1); shape (n_rows, len(valid_idx)).
    """
    idx, w = _bilinear_weights(pupil, x, y)
    pos = np.full(pupil.n_px * pupil.n_px, -1, dtype=np.int64)
    pos[valid_idx] = np.arange(valid_idx.size)
    col = np.where(idx >= 0, pos[np.maximum(idx, 0)], -1)
    w = np.where(col >= 0, w, 0.0)
    s = w.sum(1)
    bad = s <= 1e-12
    if np.any(bad):
        gx = np.asarray(pupil.grid.x)[valid_idx]
        gy = np.asarray(pupil.grid.y)[valid_idx]
        for i in np.flatnonzero(bad):
            j = int(np.argmin((gx - x[i]) ** 2 + (gy - y[i]) ** 2))
            col[i] = [j, -1, -1, -1]
            w[i] = [1.0, 0, 0, 0]
        s = w.sum(1)
    w = w / s[:, None]
    if row_weights is not None:
        w = w * np.asarray(row_weights)[:, None]
    n_rows = len(x) if n_rows is None else n_rows
    rows = np.repeat(np.arange(len(x)) if rows is None else np.asarray(rows), 4)
    keep = col.ravel() >= 0
    return scipy.sparse.csr_matrix((w.ravel()[keep], (rows[keep], col.ravel()[keep])),
                                   shape=(n_rows, valid_idx.size))


def bench_piaan(n_px: int = 120, repeats: int = 200, pupil: Optional[Pupil] = None) -> float:
    """Minimum wall time [ms] of one ``PiaanIFU.couple`` call (5 wavelengths, VLT pupil)."""
    pupil = pupil or make_pupil(n_px)
    ifu = PiaanIFU(pupil)
    rng = np.random.default_rng(0)
    phase = 0.3 * rng.standard_normal((ifu.n_wavelengths, n_px * n_px))
    ifu.couple(phase)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        ifu.couple(phase)
        best = min(best, time.perf_counter() - t0)
    return best * 1e3
