# The whole XAO design space the simulator has, in one search: loop rate and delay, the
# integrator gains and their optimization, the B-WFS phase shift and mode range, the flux split
# between the two sensors, the R-WFS band, and split or weighted fusion. The law is the
# integrator: the Fourier model's predictive law is the ideal-predictor bound (it would rank every
# predictive design first for a reason the end-to-end predictor does not share), and the IIR law
# takes fixed gains only (search=fusion compares it with the integrator).
description: rate, delay, gains, B-WFS phase shift and modes, flux split, R-WFS band, fusion at airmass 1.25
params:
  xao.rate_hz: choice(1000, 2000, 3000, 4000)
  xao.delay_frames: choice(1, 2)
  xao.gain: interval(0.2, 1.0)
  xao.bwfs.gain: interval(0.2, 1.0)
  xao.gain_mode: choice(fixed, optimized)
  xao.bwfs.phase_shift_rad: interval(0.39, 1.57)
  xao.bwfs.last_mode: choice(50, 100, 200, 400)
  xao.flux_split: interval(0.2, 0.9)
  xao.rwfs_band_m: choice([1.2e-6, 2.0e-7], [1.4e-6, 2.0e-7], [1.6e-6, 2.0e-7])
  xao.fusion: choice(split, weighted)
overrides: [airmass=1.25, xao.controller=integrator]
# p10 / p50 / p90 stand for the best quarter, the middle half and the worst quarter of the nights
conditions: {p10: 0.25, p50: 0.5, p90: 0.25}
objectives: [rho_star]
stage1: {trials: 2000}
stage2: {top_k: 6, seeds: [1, 2, 3], fidelity: quick}
stage3: {top: 1, seeds: [1, 2, 3], fidelity: paper}
