"""Acceptance checks of the control laws, written against any *loop runner* (a test helper).

A runner is ``runner(overrides: dict) -> dict``: the overrides are dotted config keys (Hydra
style, e.g. ``{"xao.controller": "predictive"}``) on top of the scenario the runner stands
for; the result has at least

* ``status``: ``"ok"`` or ``"diverged"``;
* ``wfe_nm``: residual wavefront error [nm RMS] averaged over the converged part of the run;
* ``gains`` (n_modes,): the R-WFS per-mode gains at the end of the run (optimized runs).

:func:`modal_runner` is such a runner on the modal bench
(:mod:`ristretto_grid.control.modal_sim`, no optics, ``tests/test_control_laws.py``);
:func:`e2e_runner` runs the end-to-end loop (``tests/test_control_e2e.py``): it composes the
config with the overrides, runs ``simulate`` and returns the record's ``status``, ``wfe_nm``
and the per-mode gains. The scenario dicts below (``FROZEN_FLOW``, ``STATIC_NOISY``,
``TURBULENT_NOISY``) are the overrides to start from; a key they do not set takes the schema's
default (:func:`schema_default`).

Checks: each returns the numbers it compared and raises AssertionError with them when the
check fails. The module lives next to the tests (pytest puts ``tests/`` on ``sys.path``): it
runs whole simulations, so it is no part of the library.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Mapping, Optional

import numpy as np

from ristretto_grid.config import RunConfig, XaoConfig, as_structured, compose, validate
from ristretto_grid.config import duration_s as run_duration_s
from ristretto_grid.control.laws import make_law
from ristretto_grid.control.loop import Divergence, Loop
from ristretto_grid.control.modal_sim import frozen_flow_modes, run_modal_loop
from ristretto_grid.instrument import Instrument
from ristretto_grid.servo import max_stable_gain
from ristretto_grid.simulate import simulate
from ristretto_grid.threads import one_blas_thread

Runner = Callable[[Dict[str, Any]], Mapping[str, Any]]

#: one frozen-flow layer, no noise, delay 2 (e2e overrides; the modal runner reads the same keys)
FROZEN_FLOW: Dict[str, Any] = {
    "atmosphere.heights_m": [0.0], "atmosphere.fractions": [1.0], "atmosphere.speeds_mps": [10.0],
    "atmosphere.directions_deg": [0.0], "noise.enabled": False, "xao.delay_frames": 2, "xao.gain": 0.4,
    "xao.bwfs.gain": 0.4, "xao.rate_hz": 2000.0,
}
#: static flat wavefront (no turbulence) with photon noise, delay 1, gain 1
STATIC_NOISY: Dict[str, Any] = {"atmosphere.enabled": False, "noise.enabled": True, "xao.delay_frames": 1,
                                "xao.gain": 1.0, "xao.rate_hz": 4000.0}
#: turbulence and noise (the default atmosphere), delay 1
TURBULENT_NOISY: Dict[str, Any] = {"noise.enabled": True, "xao.delay_frames": 1, "xao.gain": 1.0,
                                   "xao.rate_hz": 4000.0}


def schema_default(key: str) -> Any:
    """The schema's default of a dotted run-config key (``xao.bwfs.gain`` -> 0.5)."""
    node: Any = RunConfig()
    for part in key.split("."):
        node = getattr(node, part)
    return node


def _value(overrides: Mapping[str, Any], key: str) -> Any:
    """``overrides[key]``, else the schema's default."""
    return overrides[key] if key in overrides else schema_default(key)


def _ok(r: Mapping[str, Any]) -> bool:
    return str(r.get("status", "ok")) == "ok" and np.isfinite(float(r["wfe_nm"]))


def check_prediction_beats_integrator(runner: Runner, factor: float = 2.0,
                                      scenario: Mapping[str, Any] = FROZEN_FLOW) -> Dict[str, float]:
    """Frozen flow, one layer, no noise, delay 2: predictive residual <= integrator's / factor
    (same frame rate and fall-back gains)."""
    base = dict(scenario)
    ri = runner({**base, "xao.controller": "integrator", "xao.gain_mode": "fixed"})
    rp = runner({**base, "xao.controller": "predictive", "xao.gain_mode": "fixed"})
    out = {"wfe_integrator_nm": float(ri["wfe_nm"]), "wfe_predictive_nm": float(rp["wfe_nm"])}
    assert _ok(ri) and _ok(rp), f"a run did not converge: {out}"
    out["ratio"] = out["wfe_integrator_nm"] / out["wfe_predictive_nm"]
    assert out["ratio"] >= factor, f"prediction gains only x{out['ratio']:.2f} (< {factor}): {out}"
    return out


def check_optimized_lowers_noise(runner: Runner, scenario: Mapping[str, Any] = STATIC_NOISY) -> Dict[str, float]:
    """Static flat wavefront with noise: optimized gains leave less (noise) residual than gain 1."""
    base = {**scenario, "xao.controller": "integrator", "xao.gain": 1.0}
    rf = runner({**base, "xao.gain_mode": "fixed"})
    ro = runner({**base, "xao.gain_mode": "optimized"})
    out = {"wfe_fixed_nm": float(rf["wfe_nm"]), "wfe_optimized_nm": float(ro["wfe_nm"]),
           "median_gain": float(np.median(ro["gains"]))}
    assert _ok(rf) and _ok(ro), f"a run did not converge: {out}"
    assert out["wfe_optimized_nm"] < out["wfe_fixed_nm"], f"optimized gains do not lower the noise: {out}"
    return out


def check_gain_falls_with_snr(runner: Runner, flux_factor: float = 0.01,
                              scenario: Mapping[str, Any] = TURBULENT_NOISY) -> Dict[str, float]:
    """Turbulence + noise: dividing the WFS flux by ``1/flux_factor`` lowers the optimized gains
    (median over the modes), and the gains never exceed the stability bound."""
    base = {**scenario, "xao.controller": "integrator", "xao.gain_mode": "optimized"}
    flux = float(_value(base, "xao.rwfs.detector.flux_photons_per_ms"))
    rh = runner({**base, "xao.rwfs.detector.flux_photons_per_ms": flux})
    rl = runner({**base, "xao.rwfs.detector.flux_photons_per_ms": flux * flux_factor})
    gh, gl = np.asarray(rh["gains"]), np.asarray(rl["gains"])
    d = int(_value(base, "xao.delay_frames"))
    cap = max_stable_gain(d) / float(_value(base, "xao.gain_margin"))
    out = {"median_gain_bright": float(np.median(gh)), "median_gain_faint": float(np.median(gl)),
           "max_gain": float(max(gh.max(), gl.max())), "gain_cap": cap}
    assert out["median_gain_faint"] < out["median_gain_bright"], f"gain does not fall with the SNR: {out}"
    assert out["max_gain"] <= cap * (1 + 1e-9), f"a gain exceeds the stability bound: {out}"
    return out


def check_optimized_not_less_stable(runner: Runner, scenario: Mapping[str, Any] = TURBULENT_NOISY) -> Dict[str, Any]:
    """At delay 2: fixed gain 0.4 converges -> optimized converges too; fixed gain 1.1 (above
    g_max(2) = 1) diverges at fixed gain (unchanged behaviour) while gain_mode=optimized,
    bounded, converges."""
    base = {**scenario, "xao.delay_frames": 2, "xao.controller": "integrator"}
    r = {
        "fixed_0.4": runner({**base, "xao.gain": 0.4, "xao.gain_mode": "fixed"}),
        "optimized_0.4": runner({**base, "xao.gain": 0.4, "xao.gain_mode": "optimized"}),
        "fixed_1.1": runner({**base, "xao.gain": 1.1, "xao.gain_mode": "fixed"}),
        "optimized_1.1": runner({**base, "xao.gain": 1.1, "xao.gain_mode": "optimized"}),
    }
    out = {k: str(v.get("status")) for k, v in r.items()}
    assert _ok(r["fixed_0.4"]), f"the reference fixed-gain run diverged: {out}"
    assert _ok(r["optimized_0.4"]), f"optimized gains diverge where fixed ones converge: {out}"
    assert str(r["fixed_1.1"].get("status")) == "diverged", f"the unstable fixed gain did not diverge: {out}"
    assert _ok(r["optimized_1.1"]), f"bounded optimized gains diverged: {out}"
    return out


def check_same_seed(runner: Runner, overrides: Mapping[str, Any]) -> Dict[str, float]:
    """Same seed -> the same result (``wfe_nm`` and gains bit for bit)."""
    a = runner(dict(overrides))
    b = runner(dict(overrides))
    assert float(a["wfe_nm"]) == float(b["wfe_nm"]), f"{a['wfe_nm']} != {b['wfe_nm']}"
    if "gains" in a:
        assert np.array_equal(np.asarray(a["gains"]), np.asarray(b["gains"]))
    return {"wfe_nm": float(a["wfe_nm"])}


# ---------------------------------------------------------------------- the modal runner
def modal_runner(n_modes: int = 24, duration_s: float = 0.6, noise_rms_m: float = 20e-9,
                 r0_m: float = 0.15, diameter_m: float = 8.0) -> Runner:
    """A runner on the modal bench: frozen-flow modes (:func:`.modal_sim.frozen_flow_modes`,
    one layer at ``atmosphere.speeds_mps[0]``, off with ``atmosphere.enabled=false``), white
    measurement noise of ``noise_rms_m`` per mode and frame at the default R-WFS flux, scaled as
    ``1/sqrt(flux)`` (off with ``noise.enabled=false``), the controller of
    :func:`ristretto_grid.control.laws.make_law` for the overridden ``xao`` keys (the schema's
    defaults for the others), seeded by ``seed``. ``wfe_nm`` is
    the RMS residual summed over the modes, from the second third of the run; divergence: a
    residual above 10 um RMS."""
    flux0 = schema_default("xao.rwfs.detector.flux_photons_per_ms")

    def run(ov: Dict[str, Any]) -> Dict[str, Any]:
        x = {f.split(".", 1)[1]: v for f, v in ov.items() if f.startswith("xao.") and f.count(".") == 1}
        base = XaoConfig()
        xao = dataclasses.replace(base, **x, bwfs=dataclasses.replace(base.bwfs, gain=_value(ov, "xao.bwfs.gain")))
        rate = float(xao.rate_hz)
        n_frames = int(round(duration_s * rate))
        seed = int(_value(ov, "seed"))
        if _value(ov, "atmosphere.enabled"):
            v = float((ov["atmosphere.speeds_mps"] if "atmosphere.speeds_mps" in ov else [10.0])[0])
            phi = frozen_flow_modes(n_modes, n_frames, rate, wind_mps=v, r0_m=r0_m, diameter_m=diameter_m,
                                    seed=seed)
        else:
            phi = np.zeros((n_frames, n_modes))
        sig = 0.0
        if _value(ov, "noise.enabled"):
            flux = float(_value(ov, "xao.rwfs.detector.flux_photons_per_ms"))
            sig = noise_rms_m * np.sqrt(flux0 / flux)
        ctl = make_law(xao, n_modes, (0, 0))
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(12,)))
        res = run_modal_loop(ctl, phi, sig, rng, divergence_m=1e-5)
        if res.diverged:
            return {"status": "diverged", "wfe_nm": float("nan"), "gains": ctl.gains.copy()}
        v = res.residual_var_m2(n_frames // 3)
        return {"status": "ok", "wfe_nm": float(np.sqrt(v.sum()) * 1e9), "gains": ctl.gains.copy(),
                "controller": ctl}

    return run


# ---------------------------------------------------------------------- the end-to-end runner
class LateResidual:
    """Loop observer (:class:`~ristretto_grid.control.loop.Loop` ``observers``): the residual
    from ``from_s`` to the end of the run, after every adaptive law has had its first update
    (the record's averages start at ``t_converged_s``, before the first fit).

    Every frame from ``from_s`` on: the pupil variance of the residual at the R-WFS row
    (``total``); every ``every_s`` (1 ms) its KL-mode coefficients through the loop's projection
    (``inst.projection.coefficients_fast``, as the record's ``mode_residual_var``), whose sum
    of squares is the residual in the controlled modes (``controlled``: the part a controller
    acts on; the rest of ``total`` is the fitting error outside the controlled modes)."""

    def __init__(self, inst: Any, rate_hz: float, from_s: float, every_s: float = 1e-3):
        self.inst, self.from_s = inst, float(from_s)
        self.row = inst.rows.rwfs
        self.every = max(1, int(round(every_s * rate_hz)))
        self.n_tot, self.var_tot = 0, 0.0
        self.n_mode, self.mode_acc = 0, np.zeros(inst.n_modes)

    def __call__(self, frame: Any) -> None:
        if frame.t_s < self.from_s - 1e-12:
            return
        self.n_tot += 1
        self.var_tot += float(frame.residual_var_m2)
        if frame.k % self.every == 0:
            b = np.asarray(self.inst.projection.coefficients_fast(frame.residual_m[self.row]), dtype=np.float64)
            self.mode_acc += b * b
            self.n_mode += 1

    @property
    def total_nm(self) -> float:
        return float(np.sqrt(self.var_tot / self.n_tot) * 1e9) if self.n_tot else float("nan")

    @property
    def mode_var_nm2(self) -> np.ndarray:
        return self.mode_acc / max(self.n_mode, 1) * 1e18

    @property
    def controlled_nm(self) -> float:
        return float(np.sqrt(self.mode_var_nm2.sum())) if self.n_mode else float("nan")


def _hydra_value(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_hydra_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def e2e_runner(base_overrides: Any = ("fidelity=quick",), gains_variable: str = "gain_rwfs",
               late_from_s: Optional[float] = None, late_metric: str = "controlled") -> Runner:
    """A runner on the end-to-end loop: composes the config from ``base_overrides`` plus the
    check's overrides (``key=value`` Hydra strings; lists written as ``[a,b]``).

    ``late_from_s=None``: runs :func:`ristretto_grid.simulate.simulate` and returns the
    record's ``status``, ``wfe_nm`` and, if the record has it, the per-mode R-WFS gains
    ``gains_variable`` (dim ``mode``).

    ``late_from_s`` [s]: runs the same :class:`~ristretto_grid.control.loop.Loop` as
    ``simulate`` (same parts, seeds and frame sequence) with a :class:`LateResidual` observer
    and returns ``wfe_nm`` = the residual from ``late_from_s`` on: ``late_metric="controlled"``
    the residual in the controlled KL modes, ``"total"`` the whole residual at the R-WFS
    wavelength (both in ``wfe_controlled_nm`` / ``wfe_total_nm``), ``mode_var_nm2`` per
    mode, the record's ``wfe_record_nm``, ``gains`` (R-WFS, end of the run) and the
    ``controller`` object (its diagnostics); a diverged run: ``status="diverged"``, NaN
    ``wfe_nm``, ``reason`` and the time ``t_s``."""
    if late_metric not in ("controlled", "total"):
        raise ValueError(f"late_metric={late_metric!r}: one of controlled, total")

    def compose_run(ov: Dict[str, Any]) -> Any:
        return compose(list(base_overrides) + [f"{k}={_hydra_value(v)}" for k, v in ov.items()])

    def run(ov: Dict[str, Any]) -> Dict[str, Any]:
        ds = simulate(compose_run(ov))
        out: Dict[str, Any] = {"status": str(ds["status"].values), "wfe_nm": float(ds["wfe_nm"].values)}
        if gains_variable in ds:
            out["gains"] = np.asarray(ds[gains_variable].values)
        return out

    def run_late(ov: Dict[str, Any]) -> Dict[str, Any]:
        cfg_dc = compose_run(ov)
        validate(cfg_dc)
        cfg = as_structured(cfg_dc)
        dur = run_duration_s(cfg_dc)
        if not 0 < late_from_s < dur:
            raise ValueError(f"late_from_s={late_from_s} s: must lie inside the run (0, {dur} s)")
        with one_blas_thread():
            inst = Instrument.build(cfg_dc)
            obs = LateResidual(inst, float(cfg.xao.rate_hz), late_from_s)
            loop = Loop.from_config(inst, cfg, dur)
            loop.observers.append(obs)
            try:
                rec = loop.run()
            except Divergence as exc:
                return {"status": "diverged", "wfe_nm": float("nan"), "reason": exc.reason, "t_s": exc.t_s,
                        "gains": np.array(loop.ctrl.gains, dtype=float), "controller": loop.ctrl}
        out = {"status": "ok", "wfe_controlled_nm": obs.controlled_nm, "wfe_total_nm": obs.total_nm,
               "mode_var_nm2": obs.mode_var_nm2, "wfe_record_nm": float(rec["wfe_nm"]),
               "gains": np.asarray(rec["gain_rwfs"], dtype=float), "controller": loop.ctrl}
        out["wfe_nm"] = out["wfe_controlled_nm"] if late_metric == "controlled" else out["wfe_total_nm"]
        return out

    return run if late_from_s is None else run_late
