# The 10-layer Paranal Cn2 profile of TIPTOP's SPHERE model (SPEC section 1): written here
# only. atmosphere/paranal10.yaml uses it as its layers; atmosphere/paranal9.yaml as the
# winds it interpolates at its own heights.
heights_m: [30, 140, 281, 562, 1125, 2250, 4500, 7750, 11000, 14000]
fractions: [0.59, 0.02, 0.04, 0.06, 0.01, 0.05, 0.09, 0.04, 0.05, 0.05]
speeds_mps: [6.6, 5.9, 5.1, 4.5, 5.1, 8.3, 16.3, 10.2, 14.3, 17.5]
directions_deg: [0, 0, 0, 0, 90, -90, -90, 90, 0, 0]
