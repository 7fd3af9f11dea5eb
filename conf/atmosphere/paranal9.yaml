# 9-layer Paranal variant (SPEC section 1). It has no published winds: speeds and directions
# null = the winds of the 10-layer profile (wind_reference: atmosphere_profile/paranal10.yaml)
# interpolated at each height, then scaled to v_eff.
defaults:
  - atmosphere_schema
  - /atmosphere_profile/paranal10@wind_reference
  - _self_
name: paranal9
heights_m: [47, 140, 281, 562, 1125, 2250, 4500, 9000, 18000]
fractions: [0.5224, 0.026, 0.0444, 0.116, 0.0989, 0.0295, 0.0598, 0.043, 0.06]
speeds_mps: null
directions_deg: null
