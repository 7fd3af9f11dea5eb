# Goal configuration (SPEC section 4): 4 kHz, 1 frame delay, unmodulated 3-sided pyramid.
defaults:
  - xao_schema
name: goal
rate_hz: 4000.0
delay_frames: 1
gain: 1.0
