"""Closed-loop behaviour at fidelity=quick.

Tolerances: "converges to ~0" means the residual falls below 1 % of the static aberration;
stability means status ok with a residual well below the open-loop WFE; the Strehl and
10x figures are those of the issue.
"""
from __future__ import annotations

import numpy as np
import pytest

from ristretto_grid.config import as_structured, compose
from ristretto_grid.control.loop import Loop
from ristretto_grid.instrument import Instrument
from ristretto_grid.simulate import simulate


def _cfg(*over):
    return compose(list(over))


class _StaticAtmosphere:
    """A frozen aberration (same OPD at every wavelength and time)."""

    def __init__(self, opd_m: np.ndarray, n_wl: int):
        self._opd = np.repeat(opd_m[None, :], n_wl, axis=0)

    def opd_m(self, t_s, out=None):
        return self._opd


@pytest.mark.parametrize("lodm,tol_nm", [(False, 0.05), (True, 2.5)])
def test_static_aberration_converges_to_zero(lodm, tol_nm):
    """A static in-DM-space aberration (50 nm RMS), no turbulence, no noise.

    HODM alone: the residual goes to numerical zero (< 0.1 % of the aberration). With the LODM
    offload the LODM's fit of the offloaded modes leaves a small component outside the controlled
    modes: the bound is 5 % of the aberration.
    """
    cfg = _cfg("atmosphere.enabled=false", "noise.enabled=false", "duration_s=0.06",
               "xao.bwfs.enabled=false", "xao.optical_gain=none", "piaan.enabled=false",
               f"dm.lodm_enabled={str(lodm).lower()}")
    c = as_structured(cfg)
    inst = Instrument.build(cfg)
    rng = np.random.default_rng(3)
    coeffs = np.zeros(inst.n_modes)
    coeffs[:60] = rng.normal(0, 1, 60) / np.sqrt(np.arange(1, 61))   # in-DM-space aberration
    opd = (coeffs @ inst.modes).astype(np.float64)
    opd *= 50e-9 / np.sqrt(inst.pupil_weights @ opd ** 2)             # 50 nm RMS
    loop = Loop.from_config(inst, c, 0.06, atmosphere=_StaticAtmosphere(opd, len(inst.wavelengths_m)))
    out = loop.run()
    assert out["wfe_nm_t"][0] > 45
    assert out["wfe_nm_t"][-1] < tol_nm, out["wfe_nm_t"]


@pytest.mark.parametrize("delay,gain", [(1, 1.0), (2, 0.4)])
def test_stable_delay_gain_pairs(delay, gain):
    ds = simulate(_cfg(f"xao.delay_frames={delay}", f"xao.gain={gain}", "duration_s=0.06",
                       "xao.t_switch_s=0.03", "piaan.enabled=false"))
    assert str(ds.status.values) == "ok", str(ds.reason.values)
    assert float(ds.wfe_nm) < 0.1 * float(ds.wfe_open_loop_nm)


def test_unstable_gain_is_reported_diverged():
    ds = simulate(_cfg("xao=baseline", "xao.gain=2.5", "duration_s=0.1", "piaan.enabled=false"))
    assert str(ds.status.values) == "diverged"
    assert "rad" in str(ds.reason.values)
    assert np.all(np.isnan(ds.rho_star.values)) and np.isnan(float(ds.wfe_nm))


def test_goal_loop_median_seeing_performance():
    ds = simulate(_cfg("xao=goal", "condition=p50", "airmass=1.0", "duration_s=0.15",
                       "xao.t_switch_s=0.1", "piaan.enabled=false"))
    assert str(ds.status.values) == "ok", str(ds.reason.values)
    ol, cl = float(ds.wfe_open_loop_nm), float(ds.wfe_nm)
    assert ol / cl > 10, (ol, cl)
    # Strehl at 1600 nm from the residual WFE (Marechal): > 0.8
    s1600 = np.exp(-(2 * np.pi * cl * 1e-9 / 1600e-9) ** 2)
    assert s1600 > 0.8, (cl, s1600)


def test_bwfs_handover_lowers_low_order_residual():
    common = ["noise.enabled=false", "duration_s=0.12", "xao.t_switch_s=0.04", "piaan.enabled=false",
              "condition=p50"]
    with_b = simulate(_cfg(*common))
    without = simulate(_cfg(*common, "xao.bwfs.enabled=false"))
    assert str(with_b.status.values) == "ok" and str(without.status.values) == "ok"
    assert float(with_b.wfe_low_order_nm) < float(without.wfe_low_order_nm)


def test_same_seed_same_result_other_seed_other():
    over = ["duration_s=0.03", "xao.t_switch_s=0.015", "piaan.decimation=4"]
    a = simulate(_cfg(*over, "seed=5"))
    b = simulate(_cfg(*over, "seed=5"))
    c = simulate(_cfg(*over, "seed=6"))
    np.testing.assert_array_equal(a.wfe_nm_t.values, b.wfe_nm_t.values)
    np.testing.assert_array_equal(a.rho_star.values, b.rho_star.values)
    assert not np.array_equal(a.wfe_nm_t.values, c.wfe_nm_t.values)


def test_optical_gain_compensation_brings_modal_response_to_set_gain():
    """Closed-loop modal response (optical gain x compensation) within 20 % of 1.

    Measured with push-pull probes around the final closed-loop residual on modes that are
    not among the tracker's probe modes, so the check is not the estimate compared with itself.
    """
    from ristretto_grid.control.calibration import push_pull_amplitude_m
    from ristretto_grid.control.optical_gain import measure_optical_gains

    cfg = _cfg("condition=p75", "duration_s=0.1", "xao.t_switch_s=0.2", "noise.enabled=false",
               "piaan.enabled=false", "xao.optical_gain_update_s=0.02")
    c = as_structured(cfg)
    inst = Instrument.build(cfg)
    loop = Loop.from_config(inst, c, 0.1)
    loop.run()
    probes = set(loop.og.rwfs.probe_idx.tolist())
    idx = np.array([i for i in (3, 8, 30, 75, 150, 300, 600, 900) if i not in probes and i < inst.n_modes])
    og = measure_optical_gains(inst.rwfs.sensor, inst.rwfs.reconstructor, inst.modes,
                               loop.last_residual_m[inst.rows.rwfs].astype(np.float64),
                               idx, push_pull_amplitude_m(inst.rwfs.wavelength_m, 0.05))
    assert np.all(og < 0.95), og            # there is an optical gain to compensate
    response = og * loop.og.rwfs.compensation[idx]
    assert np.all(np.abs(response - 1.0) < 0.2), dict(zip(idx.tolist(), response.round(3).tolist()))


class _StepAtmosphere:
    """A static OPD ``before_m`` until ``t_step_s``, then ``before_m + step_m`` (every wavelength)."""

    def __init__(self, before_m: np.ndarray, step_m: np.ndarray, t_step_s: float, n_wl: int):
        self._a = np.repeat(before_m[None, :], n_wl, axis=0).astype(np.float32)
        self._b = np.repeat((before_m + step_m)[None, :], n_wl, axis=0).astype(np.float32)
        self.t_step_s = t_step_s

    def opd_m(self, t_s, out=None):
        return self._a if t_s < self.t_step_s else self._b


def _in_dm_space(inst, rms_m: float, n: int, seed: int) -> np.ndarray:
    """An OPD [m] of ``rms_m`` RMS on the first ``n`` KL modes (1/sqrt(i) spectrum)."""
    rng = np.random.default_rng(seed)
    coeffs = np.zeros(inst.n_modes)
    coeffs[:n] = rng.normal(0, 1, n) / np.sqrt(np.arange(1, n + 1))
    opd = (coeffs @ inst.modes).astype(np.float64)
    return opd * rms_m / np.sqrt(inst.pupil_weights @ opd ** 2)


@pytest.mark.parametrize("max_relocks,modulated_fraction", [(10, 0.6), (1, 0.78)])
def test_loss_of_lock_reacquires_from_a_flat_mirror(max_relocks, modulated_fraction):
    """A 900 nm RMS step (modes 1-300, 3.5 rad at 1600 nm) at 50 ms, after the hand-over to the
    unmodulated pyramid (30 ms) and to the B-WFS (40 ms): no noise, no turbulence, HODM only.

    The unmodulated pyramid cannot close on it (optical gain ~0): one loss of lock, then a
    re-acquisition on the modulated sensor from a flat HODM with the B-WFS paused, and the residual
    goes to ~0 (< 1 % of the step). With max_relocks=1 that re-acquisition is
    final: modulated from the loss of lock (frame 208: the step at frame 200 + the 2 ms detection)
    to the end, fraction (120 + 192) / 400 = 0.78 instead of (120 + 120) / 400 = 0.6.
    """
    dur = 0.1
    cfg = _cfg("atmosphere.enabled=false", "noise.enabled=false", f"duration_s={dur}", "piaan.enabled=false",
               "dm.lodm_enabled=false", "xao.t_switch_s=0.04", f"xao.max_relocks={max_relocks}")
    c = as_structured(cfg)
    inst = Instrument.build(cfg)
    loop = Loop.from_config(inst, c, dur, atmosphere=_StepAtmosphere(
        _in_dm_space(inst, 50e-9, 60, 3), _in_dm_space(inst, 900e-9, 300, 4), 0.05, len(inst.wavelengths_m)))
    out = loop.run()
    assert out["n_relocks"] == 1
    assert out["rwfs_modulated_fraction"] == pytest.approx(modulated_fraction, abs=0.01)
    assert out["t_bwfs_switch_s"] == pytest.approx(0.04)
    assert out["wfe_nm_t"][-1] < 9.0, out["wfe_nm_t"]


def test_rwfs_gate_keeps_the_modulated_sensor():
    """``xao.rwfs_min_optical_gain`` above any optical gain (1.5): the loop never hands over to the
    unmodulated pyramid (modulated fraction 1), the B-WFS still takes its modes at t_switch, and a
    static 50 nm aberration still goes to ~0 (< 1 %)."""
    cfg = _cfg("atmosphere.enabled=false", "noise.enabled=false", "duration_s=0.06", "piaan.enabled=false",
               "dm.lodm_enabled=false", "xao.t_switch_s=0.04", "xao.rwfs_min_optical_gain=1.5")
    c = as_structured(cfg)
    inst = Instrument.build(cfg)
    loop = Loop.from_config(inst, c, 0.06,
                            atmosphere=_StaticAtmosphere(_in_dm_space(inst, 50e-9, 60, 3), len(inst.wavelengths_m)))
    out = loop.run()
    assert out["rwfs_modulated_fraction"] == 1.0 and out["n_relocks"] == 0
    assert out["t_bwfs_switch_s"] == pytest.approx(0.04)
    assert out["wfe_nm_t"][-1] < 0.5, out["wfe_nm_t"]
