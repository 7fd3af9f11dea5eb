# Paper sampling (SPEC section 10): 120 px across the pupil (2 per subaperture of 60),
# 41x41 HODM, 1200 controlled KL modes, 5 s runs.
defaults:
  - fidelity_schema
name: paper
pupil_px: 120
n_subap: 60
hodm_actuators: 41
lodm_actuators: 11
n_modes: 1200
duration_s: 5.0
pyramid_padding: 3
reconstructor_dtype: int16   # loop matvec storage: int16 (row-scaled, control/reconstructor.py) | float32
# couplings and Strehl sampled every 1 ms (4 frames at 4 kHz, 2 at 2 kHz), not every frame: the
# science rows feed nothing back (the loop is the same frame by frame). The cost is a sampling
# error of the time average. Measured (pipelines/science_sampling.py, p50, X1.25, 4 kHz, delay 1,
# 1 s, every frame recorded): the 4 one-in-4 means spread by 1.8 % RMS over the 0.88 s average,
# i.e. ~0.8 % for a 5 s run, against >= 1.2 % for the standard error of the run's own time
# average (batch means): it raises a run's standard error by <= ~20 % (1 in 2: 0.54 % / 0.24 %,
# <= 2 %). 0 = every frame.
science_sample_s: 1.0e-3
