import json, sys, time, numpy as np
from ristretto_grid.config import compose, as_structured
from ristretto_grid.simulate import simulate, prepare_instrument
from ristretto_grid.optics.fitting import fit_residual_m
from ristretto_grid.optics import lwe as L
from ristretto_grid.optics.disturbances import build_disturbances
CALM = ["atmosphere.enabled=false", "noise.enabled=false", "dm.lodm_enabled=false", "duration_s=0.25",
        "xao.t_switch_s=0.05", "xao.bootstrap_s=0.01", "lwe.enabled=true", "seed=1"]
P = ["lwe.modes=[{kind:petal,amplitude_m:3e-7,terms:[piston]}]"]
cfg = compose(CALM + P + ["xao.petal_modes=3"])
inst = prepare_instrument(cfg)
w = inst.pupil_weights
def rms(x): m = w @ x; return float(np.sqrt(max(w @ (x * x) - m * m, 0)))
sc = as_structured(cfg)
rng = np.random.default_rng(np.random.SeedSequence(1, spawn_key=(7921,)))
(lwe,) = build_disturbances(sc.lwe, sc.vibration, 4000.0, inst.pupil, inst.hodm, 0.25, rng)
opd = lwe.opd_m(0.2).astype(np.float64)
M = inst.modes.astype(np.float64)
modal = opd - ((M * w) @ opd) @ M
print("t=0.2 LWE rms", rms(opd), "actuator floor", rms(fit_residual_m(inst.hodm, opd)), "modal-basis floor", rms(modal),
      "n_act", inst.hodm.n_act, flush=True)
for name, ov in (("ideal", ["ablation.ideal_sensor=true"]), ("real", []), ("rwfs-petal", ["xao.petal_sensor=rwfs"])):
    t = time.time()
    ds = simulate(compose(CALM + P + ["xao.petal_modes=3"] + ov))
    mv = ds.mode_residual_var.values
    print(name, str(ds.status.values), "rho", float(ds.rho_star_mean), "floor", float(ds.rho_star_lwe_fit_mean),
          "wfe", float(ds.wfe_nm), "fit", float(ds.lwe_fit_residual_nm), "modal resid nm", np.sqrt(np.nansum(mv)),
          "petal-mode resid nm", np.sqrt(mv[1000:]), "KL<100", np.sqrt(np.nansum(mv[:100])), "KL>=100", np.sqrt(np.nansum(mv[100:1000])),
          time.time() - t, flush=True)
