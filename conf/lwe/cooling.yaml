# Low-wind effect, local cooling: a step across each spider decaying exponentially over
# cooling_width_m [m] on both sides (ristretto_grid/optics/lwe.py); step RMS amplitude_m [m OPD],
# Gauss-Markov at correlation_hz [Hz]. Width and amplitude are placeholders, not measured values.
name: cooling
enabled: true
# temporal_order: the coefficients' time model. 1 (default, kept for the existing runs): first-order
# Gauss-Markov, PSD falling as f^-2 above correlation_hz (a random-walk-like path the loop cannot follow:
# its servo lag keeps 2 Hz petal pistons at ~10x their fitting floor). 2, physically preferred: critically
# damped second order, same RMS and corner, PSD falling as f^-4, a smooth path, as a thermal process (the
# spiders' radiative cooling and the air they cool) has a finite rate of change. 2 changes LWE runs only.
temporal_order: 1
cooling_width_m: 0.2
modes:
  - kind: cooling
    amplitude_m: 200e-9
    correlation_hz: 2.0
    spiders: [0, 1, 2, 3]
