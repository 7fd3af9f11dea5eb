# The low-wind-effect grid (issue 13): LWE off / petal / local cooling (conf/lwe/*.yaml) x
# p10, p50 x 2 and 4 kHz x B-WFS (Zernike pi/8, Zernike pi/2, unmodulated 3-sided pyramid: the
# B-WFS schema has every pyramid field) at airmass 1.25 = 36 runs. Same format as paper60.yaml.
# The LWE amplitudes of conf/lwe/*.yaml are placeholders within SPEC section 5's range.
name: lwe
axes:
  - lwe: [disabled, petal, cooling]
  - condition: [p10, p50]
  - xao.rate_hz: [2000.0, 4000.0]
  - xao.bwfs.type: [zernike, zernike, pyramid]
    xao.bwfs.phase_shift_rad: [0.39269908169872414, 1.5707963267948966, 0.39269908169872414]
  # further axes of issue 13 item 4, to add once the above runs:
  # - xao.bwfs.last_mode: [50, 100]
  # - xao.bwfs.min_optical_gain: [0.3, 0.0]      # hand-over gate on / off
overrides:
  - airmass=1.25
