# The reduced low-wind-effect scan (conf/grid/lwe_scan.yaml without the low-wind condition and the
# optimized gains): step RMS 0.1, 0.3, 0.5, 1.0 um x cooling width 0.05, 0.2, 0.5 m and .inf (petal
# piston) x petal modes off / on, the LWE alone (no turbulence; detector noise on), 2 kHz, delay 1,
# fixed gain 1.0, airmass 1.0 = 32 points; with `seed=1,2,3 duration_s=0.2` 96 runs, about 20 min on
# one core at quick fidelity. Figures and table: `pipelines/lwe_report STORE`.
name: lwe_scan_quick
axes:
  - lwe.amplitude_m: [1.0e-7, 3.0e-7, 5.0e-7, 1.0e-6]
  - lwe.cooling_width_m: [0.05, 0.2, 0.5, .inf]
  - xao.petal_modes: [0, 3]
overrides:
  - lwe=cooling
  - condition=p50
  - atmosphere.enabled=false
  - xao.rate_hz=2000.0
  - xao.delay_frames=1
  - xao.gain=1.0
  - airmass=1.0
