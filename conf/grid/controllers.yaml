# The control laws side by side. The 4 loop settings of paper60 (2 rates x 2 (delay, gain)
# pairs) x xao.gain_mode (fixed | optimized) x xao.controller (integrator | predictive) at p10 / p50 /
# p90, airmass 1.25 = 48 runs (one seed; add `seed=1,2,3` on the command line for the closing
# note's mean and standard error). predictive + optimized: the predictor's fall-back integrator
# also has optimized gains. Format: ristretto_grid/grid/expand.py.
name: controllers
axes:
  - condition: [p10, p50, p90]
  - xao.rate_hz: [2000.0, 4000.0]
  - xao.delay_frames: [1, 2]
    xao.gain: [1.0, 0.4]
  - xao.gain_mode: [fixed, optimized]
  - xao.controller: [integrator, predictive]
overrides: [airmass=1.25]
