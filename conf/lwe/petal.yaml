# Low-wind effect, petal mode (SPEC section 5; model in ristretto_grid/optics/lwe.py): piston, tip and
# tilt of the 4 quadrants, each an independent Gauss-Markov process (stationary RMS amplitude_m [m OPD],
# corner frequency correlation_hz [Hz]) at full amplitude from t = 0. The amplitudes and frequencies are
# placeholders within the SPEC's range (up to 1 um, 1-10 Hz), not measured values.
name: petal
enabled: true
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
