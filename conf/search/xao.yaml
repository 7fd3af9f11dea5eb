# The XAO design space of the axes the simulator has: loop rate and delay, the integrator
# gains, the control law, the B-WFS phase shift and mode range. Adding an axis is one line
# under params (Hydra's override grammar: interval(a, b), choice(...), range(a, b), tag(log, ...)).
description: rate, delay, gains, law, B-WFS phase shift and mode range at airmass 1.25
params:
  xao.rate_hz: choice(1000, 2000, 3000, 4000)
  xao.delay_frames: choice(1, 2)
  xao.gain: interval(0.2, 1.0)
  xao.bwfs.gain: interval(0.2, 1.0)
  xao.gain_mode: choice(fixed, optimized)
  xao.controller: choice(integrator, predictive)
  xao.bwfs.phase_shift_rad: interval(0.39, 1.57)
  xao.bwfs.last_mode: choice(50, 100, 200, 400)
overrides: [airmass=1.25]
# p10 / p50 / p90 stand for the best quarter, the middle half and the worst quarter of the nights
conditions: {p10: 0.25, p50: 0.5, p90: 0.25}
objectives: [rho_star]
stage1: {trials: 300}
stage2: {top_k: 5, seeds: [1, 2, 3], fidelity: quick}
stage3: {top: 1, seeds: [1, 2, 3], fidelity: paper}
