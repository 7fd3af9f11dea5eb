# The sensor-fusion design grid: at airmass 1.25, the conditions p10 / p50 / p90 x 2 and 4 kHz
# (delay 1, gain 1: the goal loop) x xao.fusion (split = today, weighted = per-mode
# inverse-variance fusion of both sensors on KL 1-100) x the control law (today's integrator,
# and an IIR law: a lag-compensated double integrator (gain 0.6) on KL 1-100, the integrator on
# 101-400, a leaky one (pole 0.99, gain 0.7) on 401-; the best of a few on the Fourier model's
# WFE at p50 / 2 kHz, docs/findings/fusion.md) x three flux splits (null = today's
# 4.1e5 / 1.3e5 ph/ms, i.e. 76 % to the R-WFS; 50 %; 90 %) = 72 points; add seeds on the
# command line (`seed=1,2,3`). Same format as controllers.yaml. The full factorial is 216 quick
# runs with 3 seeds; conf/grid/fusion_ofat.yaml is its one-factor-at-a-time subset from the
# baseline point.
name: fusion
axes:
  - condition: [p10, p50, p90]
  - xao.rate_hz: [2000.0, 4000.0]
  - xao.fusion: [split, weighted]
  - xao.controller: [integrator, iir]
    xao.iir_bins: [[1], [1, 101, 401]]
    xao.iir_gain: [[1.0], [0.6, 1.0, 0.7]]
    xao.iir_poles: [[[1.0]], [[1.0, 0.9], [1.0], [0.99]]]
    xao.iir_zeros: [[[]], [[0.8], [], []]]
  - xao.flux_split: [null, 0.5, 0.9]
overrides:
  - airmass=1.25
  - xao.delay_frames=1
  - xao.gain=1.0
