# The low-wind-effect scan: rho_star against the LWE step amplitude, per cooling width, with the
# HODM's fitting floor of each run beside it (rho_star_lwe_fit, control/fitting_floor.py).
# Step RMS (lwe.amplitude_m: 0.1, 0.3, 0.5, 1.0 um, 2 Hz across the 4 spiders, conf/lwe/cooling.yaml,
# with the second-order time model, lwe.temporal_order=2: the first order's f^-2 tail puts 2 Hz petal
# pistons at ~10x their floor by servo lag alone, docs/findings/lwe.md) x cooling width (0.05, 0.2,
# 0.5 m and .inf: the petal piston, optics/lwe.py) x {LWE only (no turbulence; the detector noise
# stays), the low-wind condition (conf/condition/lowwind.yaml)} x petal modes off / on
# (xao.petal_modes) x fixed / optimized gains at 2 kHz, delay 1, airmass 1.0 = 128 points; add
# `seed=1,2,3` on the command line (384 runs, about 50 min on 1 worker beside another sweep, quick).
# Figures and table: `pipelines/lwe_report STORE` (ristretto_grid/analysis/lwe.py, the scan part).
# The LWE-only, fixed-gain part (first-order time model): conf/grid/lwe_scan_quick.yaml.
name: lwe_scan
axes:
  - lwe.amplitude_m: [1.0e-7, 3.0e-7, 5.0e-7, 1.0e-6]
  - lwe.cooling_width_m: [0.05, 0.2, 0.5, .inf]
  - condition: [p50, lowwind]
    atmosphere.enabled: [false, true]
  - xao.petal_modes: [0, 3]
  - xao.gain_mode: [fixed, optimized]
overrides:
  - lwe=cooling
  - lwe.temporal_order=2
  - xao.rate_hz=2000.0
  - xao.delay_frames=1
  - xao.gain=1.0
  - airmass=1.0
