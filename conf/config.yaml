# Top-level run config. Every group is backed by a dataclass schema in
# ristretto_grid/config.py: unknown keys and wrong types fail at composition.
defaults:
  - run_schema
  - condition: p50
  - atmosphere: paranal10
  - fidelity: quick
  - xao: goal
  - lwe: disabled
  - grid: paper60
  - cluster: local
  - _self_

airmass: 1.0
seed: 1
duration_s: null     # null: the fidelity's default (quick 0.5 s, paper 5 s)
