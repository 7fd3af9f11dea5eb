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
# couplings and Strehl sampled at most every 1 ms, not every frame: every 3 frames at 4 kHz and
# every frame at 2 kHz (control/loop.py science_stride: the stride is coprime with the 500 Hz
# LODM offload cycle, 8 frames at 4 kHz, 4 at 2 kHz). The science rows feed nothing back (the
# loop is the same frame by frame). Why coprime: the star coupling follows the offload cycle,
# so a stride that divides it samples only some of its phases and biases rho_star; a coprime
# stride visits every phase (pipelines/science_sampling.py measures it).
# 0 = every frame.
science_sample_s: 1.0e-3
