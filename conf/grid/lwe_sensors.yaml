# The B-WFS types under the low-wind effect and strong turbulence: B-WFS type (Zernike pi/10, pi/8,
# pi/2 and the unmodulated 3-sided pyramid) x condition (p10 to p90) x airmass (1.25, 2.0) x petal
# piston step RMS (0.3, 1.0 um: lwe=cooling at infinite width, the second-order time model of
# conf/lwe/petal.yaml's comment, 2 Hz) x the B-WFS hand-over gate (`xao.bwfs.min_optical_gain` 0.3,
# the default, and 0 = off, so that the divergences the gate prevents show as `diverged` runs), at
# 2 kHz, delay 1, gain 1, petal modes on (`xao.petal_modes=3`, measured by the B-WFS) = 160 points;
# add `seed=1,2,3` on the command line (480 runs, about 40 min on 2 workers at quick fidelity).
# Figures and table: `pipelines/lwe_report STORE` (ristretto_grid/analysis/lwe_sensors.py).
name: lwe_sensors
axes:
  - xao.bwfs.type: [zernike, zernike, zernike, pyramid]
    xao.bwfs.phase_shift_rad: [0.3141592653589793, 0.39269908169872414, 1.5707963267948966, 0.39269908169872414]
  - condition: [p10, p25, p50, p75, p90]
  - airmass: [1.25, 2.0]
  - lwe.amplitude_m: [3.0e-7, 1.0e-6]
  - xao.bwfs.min_optical_gain: [0.3, 0.0]
overrides:
  - lwe=cooling
  - lwe.cooling_width_m=inf
  - lwe.temporal_order=2
  - xao.petal_modes=3
  - xao.rate_hz=2000.0
  - xao.delay_frames=1
  - xao.gain=1.0
