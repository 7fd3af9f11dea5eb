"""Acceptance checks of issue 12's control laws, written against any *loop runner*.

A runner is ``runner(overrides: dict) -> dict``: the overrides are dotted config keys (Hydra
style, e.g. ``{"xao.controller": "predictive"}``) on top of the scenario the runner stands
for; the result has at least

* ``status``: ``"ok"`` or ``"diverged"``;
* ``wfe_nm``: residual wavefront error [nm RMS] averaged over the converged part of the run;
* ``gains`` (n_modes,): the R-WFS per-mode gains at the end of the run (optimized runs).

:func:`modal_runner` is such a runner on the modal bench (:mod:`.modal_sim`, no optics): the
tests use it now. After the loop split (issue 11) the same checks run on the end-to-end loop
with a runner that composes the config with the overrides, runs ``simulate`` and returns the
record's ``status``, ``wfe_nm`` and the per-mode gains; the scenario dicts below
(``FROZEN_FLOW``, ``STATIC_NOISY``, ``TURBULENT_NOISY``) are the e2e overrides to start from.

Checks (issue 12, item 4): each returns the numbers it compared and raises AssertionError with
them when the check fails.
"""
from __future__ import annotations

from typing import Any, Callable, Dict, Mapping

import numpy as np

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
    from ..config import DetectorConfig
    from .modal_gains import max_stable_gain

    base = {**scenario, "xao.controller": "integrator", "xao.gain_mode": "optimized"}
    flux = float(base.get("xao.rwfs.detector.flux_photons_per_ms", DetectorConfig().flux_photons_per_ms))
    rh = runner({**base, "xao.rwfs.detector.flux_photons_per_ms": flux})
    rl = runner({**base, "xao.rwfs.detector.flux_photons_per_ms": flux * flux_factor})
    gh, gl = np.asarray(rh["gains"]), np.asarray(rl["gains"])
    d = int(base.get("xao.delay_frames", 1))
    cap = max_stable_gain(d) / float(base.get("xao.gain_margin", 2.0))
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
    :func:`.laws.make_law` for the overridden ``xao`` keys, seeded by ``seed``. ``wfe_nm`` is
    the RMS residual summed over the modes, from the second third of the run; divergence: a
    residual above 10 um RMS."""
    from ..config import DetectorConfig, XaoConfig
    from .laws import make_law
    from .modal_sim import frozen_flow_modes, run_modal_loop

    flux0 = DetectorConfig().flux_photons_per_ms

    def run(ov: Dict[str, Any]) -> Dict[str, Any]:
        x = {f.split(".", 1)[1]: v for f, v in ov.items() if f.startswith("xao.") and f.count(".") == 1}
        xd = {k: getattr(XaoConfig(), k) for k in XaoConfig.__dataclass_fields__ if k not in ("rwfs", "bwfs")}
        xd.update(x)
        xd["bwfs"] = {"gain": ov.get("xao.bwfs.gain", 0.5)}
        rate = float(xd["rate_hz"])
        n_frames = int(round(duration_s * rate))
        seed = int(ov.get("seed", 1))
        if ov.get("atmosphere.enabled", True):
            v = float((ov.get("atmosphere.speeds_mps") or [10.0])[0])
            phi = frozen_flow_modes(n_modes, n_frames, rate, wind_mps=v, r0_m=r0_m, diameter_m=diameter_m,
                                    seed=seed)
        else:
            phi = np.zeros((n_frames, n_modes))
        sig = 0.0
        if ov.get("noise.enabled", True):
            flux = float(ov.get("xao.rwfs.detector.flux_photons_per_ms", flux0))
            sig = noise_rms_m * np.sqrt(flux0 / flux)
        ctl = make_law(xd, n_modes, (0, 0))
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(12,)))
        res = run_modal_loop(ctl, phi, sig, rng, divergence_m=1e-5)
        if res.diverged:
            return {"status": "diverged", "wfe_nm": float("nan"), "gains": ctl.gains.copy()}
        v = res.residual_var_m2(n_frames // 3)
        return {"status": "ok", "wfe_nm": float(np.sqrt(v.sum()) * 1e9), "gains": ctl.gains.copy(),
                "controller": ctl}

    return run


# ---------------------------------------------------------------------- the end-to-end runner
def e2e_runner(base_overrides: Any = ("fidelity=quick",), gains_variable: str = "gain_rwfs") -> Runner:
    """A runner on the end-to-end loop (for after the loop split of issue 11 wires
    :func:`.laws.make_law` in): composes the config from ``base_overrides`` plus the check's
    overrides (``key=value`` Hydra strings; lists written as ``[a,b]``), runs
    :func:`ristretto_grid.simulate.simulate` and returns the record's ``status``, ``wfe_nm`` and,
    if the record has it, the per-mode R-WFS gains ``gains_variable`` (dim ``mode``)."""
    def fmt(v: Any) -> str:
        if isinstance(v, (list, tuple)):
            return "[" + ",".join(fmt(x) for x in v) + "]"
        if isinstance(v, bool):
            return "true" if v else "false"
        return str(v)

    def run(ov: Dict[str, Any]) -> Dict[str, Any]:
        from ..config import compose
        from ..simulate import simulate

        cfg = compose(list(base_overrides) + [f"{k}={fmt(v)}" for k, v in ov.items()])
        ds = simulate(cfg)
        out: Dict[str, Any] = {"status": str(ds["status"].values), "wfe_nm": float(ds["wfe_nm"].values)}
        if gains_variable in ds:
            out["gains"] = np.asarray(ds[gains_variable].values)
        return out

    return run
