# Reduced sampling for demos, tests and the quick 60-run grid; same code path as paper.
# The HODM keeps its 41x41 actuators (the real device); the pupil is sampled at 96 px
# (2 px per subaperture of 48) and 1000 KL modes are controlled; runs last 0.5 s.
# Why 96 px: a coarser pupil (48-80 px) leaves a pixel-scale fitting residual that pushes the
# unmodulated pyramid out of its linear range at p90 / airmass 2, and the loop loses lock.
defaults:
  - fidelity_schema
name: quick
pupil_px: 96
n_subap: 48
hodm_actuators: 41
lodm_actuators: 11
n_modes: 1000
duration_s: 0.5
pyramid_padding: 3
reconstructor_dtype: int16   # loop matvec storage: int16 (row-scaled, control/reconstructor.py) | float32
