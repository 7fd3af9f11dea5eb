# The low-wind-effect grid: LWE off / petal / local cooling (conf/lwe/*.yaml) x
# (p10, p50, and p50 without atmosphere: the LWE-only points) x 2 and 4 kHz x B-WFS (Zernike pi/8,
# Zernike pi/2, unmodulated 3-sided pyramid: the B-WFS schema has every pyramid field) at airmass
# 1.25 = 54 runs. Same format as paper60.yaml. The keys of one entry are zipped: the third step of
# the condition entry is p50 with `atmosphere.enabled=false` (no turbulence; the detector noise and the
# LWE stay), so the LWE's own cost shows without the atmosphere's. The LWE amplitudes of
# conf/lwe/*.yaml are placeholders within SPEC section 5's range.
# Figures and table: `pipelines/lwe_report STORE` (ristretto_grid/analysis/lwe.py).
# The B-WFS variants (number of B-WFS modes, hand-over gate off) are the axes of
# conf/grid/lwe_bwfs.yaml (their product with this grid, 216 runs, is too long for a quick sweep).
name: lwe
axes:
  - lwe: [disabled, petal, cooling]
  - condition: [p10, p50, p50]
    atmosphere.enabled: [true, true, false]
  - xao.rate_hz: [2000.0, 4000.0]
  - xao.bwfs.type: [zernike, zernike, pyramid]
    xao.bwfs.phase_shift_rad: [0.39269908169872414, 1.5707963267948966, 0.39269908169872414]
overrides:
  - airmass=1.25
