# Low-wind effect, smooth mode: the HODM's least-squares fit of a petal-piston pattern (what a loop that
# cannot see the spider discontinuities leaves); placeholders as in petal.yaml.
name: smooth
enabled: true
# temporal_order: the coefficients' time model. 1 (default, kept for the existing runs): first-order
# Gauss-Markov, PSD falling as f^-2 above correlation_hz (a random-walk-like path the loop cannot follow:
# its servo lag keeps 2 Hz petal pistons at ~10x their fitting floor). 2, physically preferred: critically
# damped second order, same RMS and corner, PSD falling as f^-4, a smooth path, as a thermal process (the
# spiders' radiative cooling and the air they cool) has a finite rate of change. 2 changes LWE runs only.
temporal_order: 1
modes:
  - kind: smooth
    amplitude_m: 150e-9
    correlation_hz: 2.0
    quadrants: [0, 1, 2, 3]
    terms: [piston]
