# A search over the fake runner with a known optimum (ristretto_grid.grid.testing:fake_optimum),
# for tests: give cluster.runner=ristretto_grid.grid.testing:fake_optimum too.
description: known optimum at gain 0.62, phase shift 1.1 rad, delay 1
params:
  xao.gain: interval(0.1, 1.5)
  xao.bwfs.phase_shift_rad: interval(0.3, 2.0)
  xao.delay_frames: choice(1, 2)
overrides: [duration_s=0.02]
conditions: {p10: 0.25, p50: 0.5, p90: 0.25}
objectives: [rho_star]
stage1: {trials: 60, runner: "ristretto_grid.grid.testing:fake_optimum"}
stage2: {top_k: 3, seeds: [1, 2, 3], fidelity: quick}
stage3: {top: 1, seeds: [1, 2, 3], fidelity: paper}
