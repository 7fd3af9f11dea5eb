"""The closed-loop frame loop (SPEC section 4).

One time step is one loop frame at ``xao.rate_hz``. In frame k:

1. the atmosphere gives the turbulent OPD at every wavelength (R-WFS, B-WFS, science),
   each on its own DAR-shifted footprint;
2. the DMs apply the modal command computed ``delay_frames`` frames earlier (a measurement of
   frame k acts from frame k + d): HODM (stroke clipped, dead actuators at 0) + LODM (linear
   rise);
3. the R-WFS (and, after ``t_switch_s``, the B-WFS) measure the residual; the modal
   integrator c <- (1 - leak) c + G_R R_R s_R + G_B R_B s_B updates the modal state, with G
   holding the loop gain, the bootstrap ramp and the optical-gain compensation per mode;
   after the switch the B-WFS takes modes ``first_mode..last_mode`` (G_R = 0 there);
4. the science outputs: residual phase at each science wavelength -> PIAAN couplings, Marechal
   Strehl, residual WFE, decimated time series, long-exposure PSF at 730 nm.

Every 1/offload_rate_hz the HODM's first ``offload_modes`` KL modes are offloaded to the LODM
(its least-squares fit of those modes, times ``offload_gain``); the fast loop then releases them.

Bootstrap from open loop: the modal gains ramp linearly from ``bootstrap_gain_factor`` to 1
over ``bootstrap_frames`` frames, and optical gains are first measured once the residual has
come down (after the ramp), so the unmodulated pyramid closes from its non-linear regime on
low gains. An unmodulated pyramid R-WFS first runs for ``bootstrap_s`` on the same pyramid
modulated at ``bootstrap_modulation_lod``, on its first ``bootstrap_modes`` modes (default: all
controlled modes), then hands over with its optical gains measured on the residual. All modes,
because with the first 300 only (measured, p90 / airmass 2, quick) the hand-over came at 230 nm
with 140 nm in the uncontrolled modes 300-1000: the optical gains measured there (0.30-0.49)
were those of a worse residual than the unmodulated loop's (true 0.57-0.67 at 150 nm), so the
compensated gain stood at 1.35-1.95 (delay-1 limit 2) until the next update, and every
re-acquisition had to restart modes 300-1000 from zero; with all modes the modulated loop
reaches the unmodulated one's 150 nm and the measured gains match (0.57-0.65 measured at the
hand-over, 0.58-0.67 true just after).
Divergence: after a grace period (ramp + 20 ms), a residual RMS phase at 1600 nm
above ``divergence_rad_1600`` for longer than ``divergence_time_s`` (or a non-finite value)
stops the run; it is reported ``diverged`` with the time and no numbers.

B-WFS hand-over gate: at t_switch the B-WFS optical gain is measured on the residual; if its
mean is below ``xao.bwfs.min_optical_gain`` the hand-over waits (re-checked every
``optical_gain_update_s``); the time it happened is ``t_bwfs_switch_s``.

R-WFS hand-over gate (optional, ``xao.rwfs_min_optical_gain``, 0 = off): the hand-over from the
modulated to the unmodulated pyramid waits while the unmodulated sensor's mean optical gain on
the residual is below it (re-checked every ``optical_gain_update_s``; the B-WFS may take its
modes meanwhile). Measured at quick, goal, after the modulated acquisition (seeds 0, 1): mean
OG 0.63 at p90 / airmass 2; 0.736-0.91 at p10, p50, p75 / airmass 1, p75 / airmass 2 and p90 /
airmass 1 and 1.25. At 0.68 p90 / airmass 2 stays modulated (150 nm over 0.5 s, no loss of lock,
~2.5x the wall time at quick) and those other points hand over as before.

Loss of lock: if, after the hand-over, the residual exceeds ``relock_rad_1600`` for
``relock_time_s``, the loop re-acquires from scratch on the modulated sensor (counted in
``n_relocks`` and ``rwfs_modulated_fraction``): the HODM modal state and the delay line restart
flat (the LODM keeps its shape), the modulated sensor runs for ``bootstrap_s`` on all its
``bootstrap_modes`` modes (gains ramped as at the start), the B-WFS gives its modes back until the
re-acquisition ends and then passes its gate again, and the divergence check pauses for 20 ms (a
stable modulated loop is back below the divergence threshold by then). The ``max_relocks``-th
re-acquisition is final: the loop stays on the modulated sensor to the end of the run. A loop
that is unstable also when modulated still diverges. Why (measured at p90 / airmass 2, quick,
goal): the loss of lock is a local run-away of rim actuators (outer edge and central
obstruction), where the unmodulated pyramid's closed-loop actuator gain (1.7 on a flat
wavefront) falls to ~0 at a local residual of 1.3-1.6 rad at 1600 nm and is negative (-0.37)
at 4.7 rad; the integrator then drives them to the stroke (3.5 um OPD bumps, local slopes ~17x the 5 lambda/D modulation), out of the
capture range of both sensors. Keeping that state, or keeping the pi/8 Zernike (far in its
non-linear regime at the relock residual) on modes 1-100, made the re-acquisition fail and the
run diverge; restarting flat re-closes in ~5-10 ms, as from open loop.

Averaging rule for long-exposure quantities: from t_conv = t_switch + 20 ms when the B-WFS is
used (t_conv = 20 ms + ramp otherwise), capped at half the run duration, to the end.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional

import numpy as np



@dataclass
class FrameTimer:
    """Accumulated wall time per part of the frame [s]."""

    parts: Dict[str, float] = field(default_factory=dict)
    frames: int = 0

    def add(self, name: str, dt: float) -> None:
        self.parts[name] = self.parts.get(name, 0.0) + dt

    def breakdown_ms(self) -> Dict[str, float]:
        n = max(self.frames, 1)
        return {k: 1e3 * v / n for k, v in self.parts.items()}


class Divergence(Exception):
    def __init__(self, t_s: float, reason: str):
        super().__init__(reason)
        self.t_s = t_s
        self.reason = reason


def averaging_start_s(cfg: Any, duration_s: float) -> float:
    """Start of the averaging window of the long-exposure quantities (see module docstring)."""
    x = cfg.xao
    ramp_s = x.bootstrap_frames / x.rate_hz
    t = (x.t_switch_s + 0.02) if (x.bwfs.enabled and x.t_switch_s < duration_s) else (0.02 + ramp_s)
    return min(t, 0.5 * duration_s)


class Loop:
    """Closed-loop simulation of one run on a built :class:`~ristretto_grid.instrument.Instrument`.

    ``run()`` returns a dict of record values (see :mod:`ristretto_grid.record`).
    """

    def __init__(self, inst: Any, cfg: Any, duration_s: float, timer: Optional[FrameTimer] = None,
                 bench: bool = False):
        from ..optics.atmosphere import Atmosphere
        from ..wfs.detector import Detector

        self.inst = inst
        self.cfg = cfg
        x = cfg.xao
        self.rate_hz = float(x.rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.duration_s = float(duration_s)
        self.n_frames = max(1, int(round(self.duration_s * self.rate_hz)))
        self.delay = int(x.delay_frames)
        self.timer = timer or FrameTimer()

        self.atm = Atmosphere.from_config(cfg, inst.pupil, inst.wavelengths_m, self.duration_s)
        # detector noise streams are independent of the phase-screen streams
        ss = np.random.SeedSequence(int(cfg.seed), spawn_key=(7919,))
        ss_r, ss_b, ss_0 = ss.spawn(3)
        noise = bool(cfg.noise.enabled)
        self.det_r = Detector.from_config(x.rwfs.detector, self.dt, np.random.default_rng(ss_r), noise,
                                          pixels=inst.rwfs.valid_index)
        self.det_b = (Detector.from_config(x.bwfs.detector, self.dt, np.random.default_rng(ss_b), noise,
                                           pixels=inst.bwfs.valid_index) if inst.bwfs is not None else None)

        self.boot_frames = 0
        if inst.rwfs_boot is not None and not bench:
            self.boot_frames = int(round(x.bootstrap_s * self.rate_hz))
            self.det_0 = Detector.from_config(x.rwfs.detector, self.dt, np.random.default_rng(ss_0), noise,
                                              pixels=inst.rwfs_boot.valid_index)

        n_modes = inst.n_modes
        self.n_modes = n_modes
        self.use_b = bool(x.bwfs.enabled) and inst.bwfs is not None
        self.b_lo, self.b_hi = int(x.bwfs.first_mode) - 1, int(x.bwfs.last_mode)
        self.gain_r = np.full(n_modes, float(x.gain))
        self.gain_b = np.full(self.b_hi - self.b_lo, float(x.bwfs.gain))
        self.leak = float(x.leak)
        self.switch_frame = int(round(x.t_switch_s * self.rate_hz)) if self.use_b else self.n_frames + 1
        self.b_gate = float(x.bwfs.min_optical_gain)
        self.r_gate = float(x.rwfs_min_optical_gain)
        self.ramp_frames = max(1, int(x.bootstrap_frames))
        self.ramp_factor = float(x.bootstrap_gain_factor)
        self.ramp_modes = float(x.bootstrap_mode_fraction)
        self.og_enabled = x.optical_gain != "none"
        self.og_update_frames = max(1, int(round(x.optical_gain_update_s * self.rate_hz)))
        self.offload_every = max(1, int(round(self.rate_hz / x.offload_rate_hz))) if inst.has_lodm else 0
        self.offload_gain = float(x.offload_gain)
        self.div_rad = float(x.divergence_rad_1600)
        self.div_frames = max(1, int(round(x.divergence_time_s * self.rate_hz)))
        self.grace_frames = self.boot_frames + int(round(0.02 * self.rate_hz))
        self.relock_rad = float(x.relock_rad_1600)
        self.relock_frames = max(1, int(round(x.relock_time_s * self.rate_hz)))
        self.max_relocks = int(x.max_relocks)
        self.t_conv_s = averaging_start_s(cfg, self.duration_s)
        self.conv_frame = int(round(self.t_conv_s * self.rate_hz))
        if bench:  # every part active from the first frame, no divergence stop
            self.switch_frame = 0 if self.use_b else self.switch_frame
            self.b_gate = 0.0
            self.conv_frame = 0
            self.grace_frames = self.n_frames + 1
        self.piaan_every = max(1, int(cfg.piaan.decimation))
        self.ts_every = max(1, int(round(self.rate_hz * 1e-3)))     # 1 ms time series
        self.proj_every = max(1, int(round(self.rate_hz * 5e-3)))   # modal projection every 5 ms
        self.psf_every = max(1, int(round(self.rate_hz * 2.5e-3)))  # PSF every 2.5 ms

        from .optical_gain import OpticalGainTracker
        from .calibration import push_pull_amplitude_m

        self.og_r = OpticalGainTracker(inst.rwfs, inst.R_r, inst.modes,
                                       push_pull_amplitude_m(inst.rwfs_wavelength_m, 0.05),
                                       n_modes) if self.og_enabled else None
        self.og_b = (OpticalGainTracker(inst.bwfs, inst.R_b, inst.modes,
                                        push_pull_amplitude_m(inst.bwfs_wavelength_m, 0.05),
                                        self.b_hi - self.b_lo, mode_offset=self.b_lo)
                     if (self.og_enabled and self.use_b) else None)

    # ------------------------------------------------------------------ helpers
    def _og_update(self, res: np.ndarray) -> None:
        self.og_r.update(res[0])
        if self.og_b is not None:
            self.og_b.update(res[1])

    def run(self, progress: Optional[Callable[[int, int], None]] = None) -> Dict[str, Any]:
        inst, T = self.inst, self.timer
        pc = time.perf_counter
        N = inst.pupil.n_px ** 2
        n_wl = len(inst.wavelengths_m)
        sci = inst.science_slice
        lam = np.asarray(inst.wavelengths_m)
        k_phase = (2 * np.pi / lam)[:, None]
        k_sci32 = k_phase[sci].astype(np.float32)
        phase_sci = np.empty((sci.stop - sci.start, N), dtype=np.float32)
        w64 = inst.pupil_weights                      # normalised pupil weights, sum 1
        w = w64.astype(np.float32)
        n_sci = sci.stop - sci.start

        a = np.zeros(self.n_modes)                    # modal integrator state [m OPD RMS]
        ring = np.zeros((self.delay, self.n_modes))   # states waiting to be applied
        res = np.empty((n_wl, N), dtype=np.float32)
        atm_buf = np.empty((n_wl, N), dtype=np.float32)
        dms = inst.new_dm_stack()

        # accumulators
        n_avg = 0
        rho_s = np.zeros((7, n_sci))
        rho_p = np.zeros((7, n_sci))
        n_rho = 0
        strehl_acc = np.zeros(n_sci)
        var_acc = 0.0
        lo_acc, n_lo = 0.0, 0
        ol_acc, n_ol = 0.0, 0
        mode_acc = np.zeros(self.n_modes)
        n_mode = 0
        psf_acc = None
        n_psf = 0
        clipped_acc = 0
        ts_t: List[float] = []
        ts_wfe: List[float] = []
        ts_lo: List[float] = []
        above = 0
        lost = 0
        n_relocks = 0
        n_modulated = 0
        boot_start, boot_end = 0, self.boot_frames   # modulated R-WFS for boot_start <= k < boot_end
        acq_end = self.boot_frames                    # end of the (re-)acquisition: no B-WFS before it
        switch_frame = self.switch_frame
        t_switch = None
        b_on = False                                  # the B-WFS controls its modes
        m_r_buf = np.zeros(self.n_modes, dtype=np.float32)
        div_from = self.grace_frames
        rad_per_m_1600 = 2 * np.pi / 1600e-9

        t_wall0 = pc()
        for k in range(self.n_frames):
            T = self.timer
            t = k * self.dt
            t0 = pc()
            atm_opd = self.atm.opd_m(t, out=atm_buf)  # (n_wl, N) [m]
            t1 = pc(); T.add("atmosphere", t1 - t0)

            applied = ring[k % self.delay]
            dm_opd, n_clip = dms.opd_m(applied, self.dt)
            clipped_acc += n_clip
            np.subtract(atm_opd, dm_opd[None, :], out=res)
            t2 = pc(); T.add("dm", t2 - t1)

            if k == switch_frame and not b_on and self.og_b is not None and self.b_gate > 0:
                if k < acq_end:                      # no hand-over while (re-)acquiring
                    switch_frame = acq_end
                else:
                    self.og_b.update(res[1])         # hand-over gate on the B-WFS linearity
                    if float(np.mean(self.og_b.og)) < self.b_gate:
                        switch_frame += self.og_update_frames

            b_active = k >= switch_frame and k >= acq_end
            if k == boot_end and self.og_r is not None and self.boot_frames:
                self._og_update(res)                # optical gains at the hand-over
                if float(np.mean(self.og_r.og)) < self.r_gate:
                    boot_end += self.og_update_frames   # R-WFS hand-over gate: stay modulated
            # ---- R-WFS (modulated during the bootstrap, then unmodulated)
            if k < boot_end:
                n_modulated += 1
                img = self.det_0.read(inst.rwfs_boot.image(res[0], windows_only=True))
                s_r = inst.rwfs_boot.signal(img)
                t3 = pc(); T.add("rwfs", t3 - t2)
                delta = np.zeros(self.n_modes)
                nb = inst.n_boot_modes
                delta[:nb] = inst.L_boot.matvec(s_r)
                t4 = pc(); T.add("reconstruction", t4 - t3)
                f = min(1.0, (k - boot_start) / max(1, self.boot_frames // 3))
                delta[:nb] *= self.gain_r[:nb] * (self.ramp_factor + (1 - self.ramp_factor) * f)
            else:
                img = self.det_r.read(inst.rwfs.image(res[0], windows_only=True))
                s_r = inst.rwfs.signal(img)
                t3 = pc(); T.add("rwfs", t3 - t2)
                # after the hand-over, modes 1..b_hi belong to the B-WFS: their rows are skipped
                skip = self.b_hi if (b_active and self.b_lo == 0) else 0
                m_r = inst.L_r.matvec(s_r, start=skip, out=m_r_buf)
                t4 = pc(); T.add("reconstruction", t4 - t3)
                kk = k - boot_end
                ramp = self.ramp_factor + (1 - self.ramp_factor) * min(1.0, kk / self.ramp_frames)
                g_r = self.gain_r * ramp
                if self.og_r is not None:
                    g_r = g_r * self.og_r.compensation
                delta = g_r * m_r
                if kk < self.ramp_frames and not self.boot_frames:
                    f = min(1.0, kk / self.ramp_frames)
                    n_on = max(1, int(self.n_modes * (self.ramp_modes + (1 - self.ramp_modes) * f)))
                    delta[n_on:] = 0.0
            if b_active:
                b_on = True
                if t_switch is None:
                    t_switch = t
                tb0 = pc()
                img_b = self.det_b.read(inst.bwfs.image(res[1], windows_only=True))
                s_b = inst.bwfs.signal(img_b)
                tb1 = pc(); T.add("bwfs", tb1 - tb0)
                m_b = inst.L_b.matvec(s_b)
                g_b = self.gain_b * (self.og_b.compensation if self.og_b is not None else 1.0)
                delta[self.b_lo:self.b_hi] = g_b * m_b
                T.add("reconstruction", pc() - tb1)
            t5 = pc()
            if self.leak:
                a *= (1 - self.leak)
            a += delta
            ring[k % self.delay] = a
            if self.offload_every and k % self.offload_every == self.offload_every - 1:
                dms.offload(a, self.offload_gain)
            if self.og_r is not None and k >= self.grace_frames and (
                    k - self.grace_frames) % self.og_update_frames == 0:
                self._og_update(res)
            t6 = pc(); T.add("control", t6 - t5)

            # ---- residual statistics
            r0 = res[0]
            r0_64 = r0.astype(np.float64)
            mean0 = float(w64 @ r0_64)
            var0 = float(w64 @ (r0_64 * r0_64)) - mean0 * mean0
            rms_rad = math.sqrt(max(var0, 0.0)) * rad_per_m_1600
            if not math.isfinite(rms_rad):
                raise Divergence(t, f"non-finite residual at t={t:.4f} s")
            if self.boot_frames and k >= boot_end + self.ramp_frames and n_relocks < self.max_relocks:
                lost = lost + 1 if rms_rad > self.relock_rad else 0
                if lost >= self.relock_frames:      # loss of lock: clean re-acquisition, modulated
                    n_relocks += 1
                    boot_start, acq_end = k + 1, k + 1 + self.boot_frames
                    # the last allowed re-acquisition stays on the modulated sensor to the end
                    boot_end = acq_end if n_relocks < self.max_relocks else self.n_frames + 1
                    lost = above = 0
                    div_from = boot_start + int(round(0.02 * self.rate_hz))
                    a[:] = 0.0                      # HODM restarts flat (the LODM keeps its shape)
                    ring[:] = 0.0
                    b_on = False                    # B-WFS modes back to the R-WFS until acq_end,
                    switch_frame = max(switch_frame, acq_end)   # then its gate again
            if k >= div_from:
                above = above + 1 if rms_rad > self.div_rad else 0
                if above >= self.div_frames:
                    raise Divergence(t, f"residual {rms_rad:.2f} rad RMS at 1600 nm above "
                                        f"{self.div_rad:g} rad for {above / self.rate_hz * 1e3:.1f} ms "
                                        f"(t={t:.4f} s)")
            if k % self.ts_every == 0:
                ts_t.append(t)
                ts_wfe.append(math.sqrt(max(var0, 0.0)) * 1e9)
                lo = inst.low_order_rms_m(r0)
                ts_lo.append(lo * 1e9)
                am = atm_opd[0]
                mo = float(w @ am)
                ol_acc += float(w @ (am * am)) - mo * mo
                n_ol += 1
                if k >= self.conv_frame:
                    lo_acc += lo * lo
                    n_lo += 1
            if k >= self.conv_frame:
                n_avg += 1
                var_acc += var0
                rs = res[sci]
                means = (rs @ w).astype(np.float64)
                var_sci = np.einsum("ij,ij,j->i", rs, rs, w).astype(np.float64) - means * means
                strehl_acc += np.exp(-var_sci * (k_phase[sci, 0] ** 2))
                if k % self.proj_every == 0:
                    b = inst.project_modes_fast(r0)
                    mode_acc += b * b
                    n_mode += 1
                if k % self.psf_every == 0:
                    p = inst.psf_730_fast(res[inst.psf_index] * k_phase[inst.psf_index, 0])
                    psf_acc = p.astype(np.float64) if psf_acc is None else psf_acc + p
                    n_psf += 1
            t7 = pc(); T.add("control", t7 - t6)   # residual statistics count as control

            # ---- PIAAN
            if inst.ifu is not None and k >= self.conv_frame and k % self.piaan_every == 0:
                np.multiply(res[sci], k_sci32, out=phase_sci)
                s_, p_ = inst.ifu.couple(phase_sci)
                rho_s += s_
                rho_p += p_
                n_rho += 1
            t8 = pc(); T.add("piaan", t8 - t7)
            T.frames += 1
            if progress is not None:
                progress(k + 1, self.n_frames)
        wall = pc() - t_wall0
        self.last_residual_m = res          # residual OPD of the last frame (n_wl, N), for diagnostics
        self.modal_state_m = a

        out: Dict[str, Any] = {
            "wfe_nm": math.sqrt(var_acc / max(n_avg, 1)) * 1e9,
            "wfe_low_order_nm": math.sqrt(lo_acc / max(n_lo, 1)) * 1e9 if n_lo else float("nan"),
            "wfe_open_loop_nm": math.sqrt(ol_acc / max(n_ol, 1)) * 1e9,
            "strehl": strehl_acc / max(n_avg, 1),
            "hodm_clipped": clipped_acc / self.n_frames,
            "n_relocks": n_relocks,
            "t_bwfs_switch_s": float("nan") if t_switch is None else t_switch,
            "rwfs_modulated_fraction": n_modulated / self.n_frames,
            "t_end_s": self.n_frames * self.dt,
            "t_converged_s": self.t_conv_s,
            "ms_per_frame": 1e3 * wall / self.n_frames,
            "wall_s": wall,
        }
        if n_rho:
            rho_p = rho_p / n_rho
            rho_p[0] = np.nan
            out["rho_star"] = rho_s / n_rho
            out["rho_planet"] = rho_p
        if n_mode:
            out["mode_residual_var"] = mode_acc / n_mode * 1e18
        if n_psf:
            out["psf_730"] = psf_acc / n_psf
        out["_time"] = np.asarray(ts_t)
        out["wfe_nm_t"] = np.asarray(ts_wfe)
        out["wfe_low_order_nm_t"] = np.asarray(ts_lo)
        return out
