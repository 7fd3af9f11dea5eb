# Error-budget ablation set of one configuration (`ristretto-grid budget [overrides]`,
# ristretto_grid/analysis/budget.py): 10 variants x 3 seeds. The keys of the first axis are
# zipped: each column is one variant, in the order of analysis/budget.py VARIANTS
#   full, no_noise_rwfs, no_noise_bwfs, no_noise, no_dar, no_chromatism, ideal_sensor,
#   ideal_sensor_no_noise, lag_free, floor
# (what each switch removes: README "Error budget").
name: budget
axes:
  - noise.rwfs:                 [true,  false, true,  false, true,  true,  true,  false, true,  false]
    noise.bwfs:                 [true,  true,  false, false, true,  true,  true,  false, true,  false]
    atmosphere.chromatic_shift: [true,  true,  true,  true,  false, true,  true,  true,  true,  false]
    atmosphere.index_chromatism: [true, true,  true,  true,  true,  false, true,  true,  true,  false]
    ablation.ideal_sensor:      [false, false, false, false, false, false, true,  true,  false, true]
    ablation.ideal_sensor_noise: [false, false, false, false, false, false, true, false, false, false]
    ablation.lag_free:          [false, false, false, false, false, false, false, false, true,  true]
  - seed: [1, 2, 3]
overrides: []
