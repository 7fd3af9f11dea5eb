# 10-layer Paranal Cn2 profile (SPEC section 1): the layers of atmosphere_profile/paranal10.yaml.
defaults:
  - atmosphere_schema
  - /atmosphere_profile/paranal10@_here_
  - _self_
name: paranal10
