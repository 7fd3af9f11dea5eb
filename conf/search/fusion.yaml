# The sensor-fusion design space beside the loop's: how the star's WFS photons are split between
# the R-WFS and the B-WFS (xao.flux_split, the fraction to the R-WFS), the R-WFS band
# ([centre, width] in m: its wavelength, chromatic pupil shift and index chromatism move together),
# split or inverse-variance weighted fusion of the two sensors, and the integrator against a
# leaky per-mode IIR law (one bin, pole 0.99 = leak 1 %). Same format as xao.yaml.
description: flux split, R-WFS band, fusion and law at 2 and 4 kHz, airmass 1.25
params:
  xao.rate_hz: choice(2000, 4000)
  xao.delay_frames: choice(1, 2)
  xao.gain: interval(0.2, 1.0)
  xao.bwfs.gain: interval(0.2, 1.0)
  xao.flux_split: interval(0.2, 0.9)
  xao.rwfs_band_m: choice([1.2e-6, 2.0e-7], [1.4e-6, 2.0e-7], [1.6e-6, 2.0e-7])
  xao.fusion: choice(split, weighted)
  xao.controller: choice(integrator, iir)
  xao.bwfs.phase_shift_rad: interval(0.39, 1.57)
overrides: [airmass=1.25, xao.gain_mode=fixed, "xao.iir_poles=[[0.99]]"]
conditions: {p10: 0.25, p50: 0.5, p90: 0.25}
objectives: [rho_star]
stage1: {trials: 300}
stage2: {top_k: 5, seeds: [1, 2, 3], fidelity: quick}
stage3: {top: 1, seeds: [1, 2, 3], fidelity: paper}
