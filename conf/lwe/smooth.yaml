# Low-wind effect, smooth mode: the HODM's least-squares fit of a petal-piston pattern (what a loop that
# cannot see the spider discontinuities leaves); placeholders as in petal.yaml.
name: smooth
enabled: true
modes:
  - kind: smooth
    amplitude_m: 150e-9
    correlation_hz: 2.0
    quadrants: [0, 1, 2, 3]
    terms: [piston]
