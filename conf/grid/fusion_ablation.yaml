# The B-WFS ablation of the sensor fusion: at p50 / airmass 1.25 / 2 kHz / delay 1 (gain 1, the
# goal loop), the R-WFS alone (B-WFS off), the fixed split (the B-WFS alone on KL 1-100 after
# the hand-over, today) and the per-mode inverse-variance fusion of both sensors on KL 1-100
# (control/fusion.py) = 3 runs; add seeds on the command line (`seed=1,2,3`). Same format as
# controllers.yaml. Results: docs/findings/fusion.md.
name: fusion_ablation
axes:
  - xao.bwfs.enabled: [false, true, true]
    xao.fusion: [split, split, weighted]
overrides:
  - condition=p50
  - airmass=1.25
  - xao.rate_hz=2000.0
  - xao.delay_frames=1
  - xao.gain=1.0
