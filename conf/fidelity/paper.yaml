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
# science rows feed nothing back, and the sampling adds ~0.6 % (4 kHz, 5 s) to a run's
# rho_star against its ~11 % seed-to-seed scatter (control/loop.py, README "speed")
science_sample_s: 1.0e-3
