# Low-wind condition: where the low-wind effect occurs. The LWE appears on the VLT/SPHERE when the
# ground-layer wind is below ~3 m/s (Sauvage et al. 2016, SPIE 9909, "Tackling down the low wind
# effect on SPHERE instrument"; Milli et al. 2018, SPIE 10703, "Low wind effect on VLT/SPHERE:
# impact, mitigation strategy, and results"): the lowest layer (30 m, 59 % of the Cn2 of
# paranal10) moves at 2 m/s, in the middle of the 1-3 m/s range. The other layers keep the p25
# winds (wind_mps 6.3 m/s scales the profile before the ground layer is set) and the seeing is
# p25's (0.62" at 500 nm, zenith; SPEC section 1): calm nights are good ones, and the higher
# layers are not becalmed with the ground. The seeing is a choice, not a measured joint
# statistic of seeing and ground wind.
defaults:
  - condition_schema
name: lowwind
seeing_arcsec: 0.62
wind_mps: 6.3
ground_wind_mps: 2.0
