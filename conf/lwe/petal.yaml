# Low-wind effect, petal mode (SPEC section 5; model in ristretto_grid/optics/lwe.py): piston, tip and
# tilt of the 4 quadrants, each an independent Gauss-Markov process (stationary RMS amplitude_m [m OPD],
# corner frequency correlation_hz [Hz]) at full amplitude from t = 0. The amplitudes and frequencies are
# placeholders within the SPEC's range (up to 1 um, 1-10 Hz), not measured values.
name: petal
enabled: true
# temporal_order: the coefficients' time model. 1 (default, kept for the existing runs): first-order
# Gauss-Markov, PSD falling as f^-2 above correlation_hz (a random-walk-like path the loop cannot follow:
# its servo lag keeps 2 Hz petal pistons at ~10x their fitting floor). 2, physically preferred: critically
# damped second order, same RMS and corner, PSD falling as f^-4, a smooth path, as a thermal process (the
# spiders' radiative cooling and the air they cool) has a finite rate of change. 2 changes LWE runs only.
temporal_order: 1
modes:
  - kind: petal
    amplitude_m: 150e-9
    correlation_hz: 2.0
    quadrants: [0, 1, 2, 3]
    terms: [piston]
  - kind: petal
    amplitude_m: 50e-9
    correlation_hz: 2.0
    quadrants: [0, 1, 2, 3]
    terms: [tip, tilt]
