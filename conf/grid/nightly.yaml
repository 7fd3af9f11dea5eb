# Nightly regression grid (pipelines/nightly; compared with results/baselines/nightly.zarr by
# `ristretto-grid compare`). Small and representative at fidelity=quick: good and bad seeing
# (p10, p90) x both loop rates (2, 4 kHz) x five loop settings x 3 seeds = 60 runs of 0.5 s.
# The seeds make every point a seed ensemble: `compare` judges the ensemble means in combined
# standard errors (and the tolerance), so a numerics change (another machine, BLAS, numba) that
# moves single photon-noise realisations is not a regression; `--exact` still checks bits. Every run crosses t_switch = 0.1 s, so both WFS act
# (the R-WFS alone, then the B-WFS on KL modes 1-100).
# The third (delay, gain) step, gain 2.5 at 2 frames of delay, is far beyond the stability limit
# of an integrator with 2 frames of delay (gain < 1): it must diverge, and one that stops
# diverging is a regression (any status change is). The fourth and fifth steps are the control
# adaptive laws at 2 frames of delay: optimized modal gains (xao.gain_mode=optimized, starting
# from gain 0.5) and the predictive controller (xao.controller=predictive, its integrator and
# fall-back gain 0.6); their gains differ from the fixed steps' only so that `gain` still tells
# every step apart. 5 steps x 2 conditions x 2 rates x 3 seeds = 60 runs. Same format as paper60.yaml.
name: nightly
axes:
  - condition: [p10, p90]
  - xao.rate_hz: [2000.0, 4000.0]
  - xao.gain: [1.0, 0.4, 2.5, 0.5, 0.6]          # gain first: it tells the steps apart, so cube()
    xao.delay_frames: [1, 2, 2, 2, 2]              # has the dimension gain (the rest coordinates on it)
    xao.gain_mode: [fixed, fixed, fixed, optimized, fixed]
    xao.controller: [integrator, integrator, integrator, integrator, predictive]
  - seed: [1, 2, 3]
overrides:
  - fidelity=quick
  - duration_s=0.5
  - xao.t_switch_s=0.1
