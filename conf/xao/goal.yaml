# Goal configuration (SPEC section 4): 4 kHz, 1 frame delay, unmodulated 3-sided pyramid.
defaults:
  - xao_schema
name: goal
rate_hz: 4000.0
delay_frames: 1
gain: 1.0
# R-WFS hand-over gate (control/loop.py): 0 = always hand over to the unmodulated pyramid after
# the modulated bootstrap (p90 / airmass 2 then re-acquires 2-4 times in 0.5 s at quick);
# 0.68 keeps p90 / airmass 2 on the modulated sensor (no loss of lock, at a higher wall time) and
# leaves the other conditions' hand-over unchanged.
rwfs_min_optical_gain: 0.0
