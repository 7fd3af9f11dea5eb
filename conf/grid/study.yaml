# The study grid (`ristretto-grid study`, pipelines/study; ristretto_grid/analysis/study.py):
# paper60 (SPEC section 7: 5 seeing percentiles x 3 airmasses x 2 loop rates x 2 (delay, gain)
# pairs) x 3 ablation variants x 3 seeds = 540 runs. The ablation keys are zipped, one column per
# variant, in the order of analysis/study.py VARIANTS:
#   full      everything on
#   no_dar    science residual taken on the WFS footprint (no chromatic pupil shift)
#   no_noise  noiseless R-WFS and B-WFS
# A variant's term is attributed by removal, paired by seed (full - variant; README "Error budget").
# Choose the seeds and the fidelity on the command line: `ristretto-grid study seed=1,2 fidelity=paper`.
name: study
axes:
  - condition: [p10, p25, p50, p75, p90]
  - airmass: [1.0, 1.25, 2.0]
  - xao.rate_hz: [2000.0, 4000.0]
  - xao.delay_frames: [1, 2]
    xao.gain: [1.0, 0.4]
  - atmosphere.chromatic_shift: [true, false, true]
    noise.rwfs:                 [true, true,  false]
    noise.bwfs:                 [true, true,  false]
  - seed: [1, 2, 3]
overrides: []
