# The points of conf/grid/fusion.yaml that conf/grid/fusion_ofat.yaml leaves out: p10 and p90
# at 4 kHz (today's split, flux split 0.5 and 0.9, weighted fusion with the R-WFS excluded on
# KL 1-10, the IIR law of fusion_ofat), and the IIR law and the 0.9 flux split at p10 / p90 at
# 2 kHz and p50 at 4 kHz. Add seeds on the command line (`seed=1,2,3`); table:
# `pipelines/fusion_table.py STORE [OFAT_STORE]`. Results: docs/findings/fusion.md.
name: fusion_rest
axes:
  - condition: [p10, p10, p10, p10, p10, p90, p90, p90, p90, p90, p10, p90, p50, p10, p90, p50]
    xao.rate_hz: [4000.0, 4000.0, 4000.0, 4000.0, 4000.0, 4000.0, 4000.0, 4000.0, 4000.0, 4000.0, 2000.0, 2000.0, 4000.0, 2000.0, 2000.0, 4000.0]
    xao.fusion: [split, split, weighted, split, split, split, split, weighted, split, split, split, split, split, split, split, split]
    xao.flux_split: [null, 0.5, null, null, 0.9, null, 0.5, null, null, 0.9, null, null, null, 0.9, 0.9, 0.9]
    xao.controller: [integrator, integrator, integrator, iir, integrator, integrator, integrator, integrator, iir, integrator, iir, iir, iir, integrator, integrator, integrator]
    xao.fusion_exclude_rwfs: [[], [], [1, 2, 3, 4, 5, 6, 7, 8, 9, 10], [], [], [], [], [1, 2, 3, 4, 5, 6, 7, 8, 9, 10], [], [], [], [], [], [], [], []]
    xao.iir_bins: [[1], [1], [1], [1, 101, 401], [1], [1], [1], [1], [1, 101, 401], [1], [1, 101, 401], [1, 101, 401], [1, 101, 401], [1], [1], [1]]
    xao.iir_gain: [[1.0], [1.0], [1.0], [0.6, 1.0, 0.7], [1.0], [1.0], [1.0], [1.0], [0.6, 1.0, 0.7], [1.0], [0.6, 1.0, 0.7], [0.6, 1.0, 0.7], [0.6, 1.0, 0.7], [1.0], [1.0], [1.0]]
    xao.iir_poles: [[[1.0]], [[1.0]], [[1.0]], [[1.0, 0.9], [1.0], [0.99]], [[1.0]], [[1.0]], [[1.0]], [[1.0]], [[1.0, 0.9], [1.0], [0.99]], [[1.0]], [[1.0, 0.9], [1.0], [0.99]], [[1.0, 0.9], [1.0], [0.99]], [[1.0, 0.9], [1.0], [0.99]], [[1.0]], [[1.0]], [[1.0]]]
    xao.iir_zeros: [[[]], [[]], [[]], [[0.8], [], []], [[]], [[]], [[]], [[]], [[0.8], [], []], [[]], [[0.8], [], []], [[0.8], [], []], [[0.8], [], []], [[]], [[]], [[]]]
overrides:
  - airmass=1.25
  - xao.delay_frames=1
  - xao.gain=1.0
