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
