# Low-wind effect, local cooling: a step across each spider decaying exponentially over
# cooling_width_m [m] on both sides (ristretto_grid/optics/lwe.py); step RMS amplitude_m [m OPD],
# Gauss-Markov at correlation_hz [Hz]. Width and amplitude are placeholders, not measured values.
name: cooling
enabled: true
cooling_width_m: 0.2
modes:
  - kind: cooling
    amplitude_m: 200e-9
    correlation_hz: 2.0
    spiders: [0, 1, 2, 3]
