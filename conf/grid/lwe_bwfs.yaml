# The B-WFS variants the low-wind effect stresses: under the petal LWE
# (conf/lwe/petal.yaml) at p50, airmass 1.25, 2 kHz: B-WFS type (Zernike pi/8, Zernike pi/2,
# unmodulated 3-sided pyramid) x the modes it takes (KL 1-50, 1-100) x the hand-over gate
# (`xao.bwfs.min_optical_gain` 0.3, the default, and 0 = off, so that the divergences the gate
# prevents show up as `diverged` runs) = 12 runs. Same format as paper60.yaml; add seeds on the
# command line (`seed=1,2,3`). The 100-mode, gate-on runs are points of conf/grid/lwe.yaml too
# (same run ids). Figures and table: `pipelines/lwe_report STORE`.
name: lwe_bwfs
axes:
  - xao.bwfs.type: [zernike, zernike, pyramid]
    xao.bwfs.phase_shift_rad: [0.39269908169872414, 1.5707963267948966, 0.39269908169872414]
  - xao.bwfs.last_mode: [50, 100]
  - xao.bwfs.min_optical_gain: [0.3, 0.0]
overrides:
  - lwe=petal
  - condition=p50
  - airmass=1.25
  - xao.rate_hz=2000.0
