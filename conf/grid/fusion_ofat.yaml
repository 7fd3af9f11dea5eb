# One factor at a time from the baseline point of conf/grid/fusion.yaml (p50, 2 kHz, split,
# integrator, today's flux split): each column of the zipped axis below is one run point, the
# baseline first, then one factor changed (weighted fusion; the IIR law; flux split 50 %, 90 %;
# 4 kHz; p10; p90), then the combinations the single factors suggested. Add seeds on the command
# line (`seed=1,2,3`). Results: docs/findings/fusion.md.
name: fusion_ofat
axes:
  - condition:         [p50,        p50,      p50,        p50,        p50,        p50,        p10,        p90]
    xao.rate_hz:       [2000.0,     2000.0,   2000.0,     2000.0,     2000.0,     4000.0,     2000.0,     2000.0]
    xao.fusion:        [split,      weighted, split,      split,      split,      split,      split,      split]
    xao.flux_split:    [null,       null,     null,       0.5,        0.9,        null,       null,       null]
    xao.controller:    [integrator, integrator, iir,      integrator, integrator, integrator, integrator, integrator]
    xao.iir_bins:      [[1], [1], [1, 101, 401], [1], [1], [1], [1], [1]]
    xao.iir_gain:      [[1.0], [1.0], [0.6, 1.0, 0.7], [1.0], [1.0], [1.0], [1.0], [1.0]]
    xao.iir_poles:     [[[1.0]], [[1.0]], [[1.0, 0.9], [1.0], [0.99]], [[1.0]], [[1.0]], [[1.0]], [[1.0]], [[1.0]]]
    xao.iir_zeros:     [[[]], [[]], [[0.8], [], []], [[]], [[]], [[]], [[]], [[]]]
overrides:
  - airmass=1.25
  - xao.delay_frames=1
  - xao.gain=1.0
