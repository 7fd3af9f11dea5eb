# Default tolerances of `ristretto-grid compare NEW BASELINE` (ristretto_grid/analysis/compare.py).
# A `--tolerances FILE` in the same format is merged over these (per variable).
#
# A number passes when |new - baseline| <= max(abs, rel * |baseline|), element by element
# (every fiber and wavelength of rho_star ...). NaN on both sides is equal; NaN on one side
# only is a change. Runs are compared only when both are `ok`; any status change
# (ok -> diverged, diverged -> ok, ...) is a regression, and so is a baseline run that the
# new store lacks. Variables not listed under `variables` are not compared (the report
# names them); the ones under `never` (timing, bookkeeping) cannot be compared at all.
variables:
  rho_star:                  {rel: 0.10}    # star leak per fiber and wavelength
  rho_star_mean:             {rel: 0.10}
  rho_planet:                {rel: 0.02}    # planet coupling per fiber and wavelength
  rho_planet_mean:           {rel: 0.02}
  relative_integration_time: {rel: 0.15}    # ~ rho_star / rho_planet^2: 10 % + 2 x 2 %, rounded up
  strehl:                    {abs: 0.01}    # per wavelength
  wfe_nm:                    {rel: 0.05}
  wfe_low_order_nm:          {rel: 0.10}
  wfe_open_loop_nm:          {rel: 0.02}    # the turbulence itself: seed and profile
  hodm_clipped:              {abs: 0.5}     # actuators per frame
  n_relocks:                 {abs: 0.5}     # re-acquisitions of the pyramid: any change in the count
  rwfs_modulated_fraction:   {abs: 0.02}    # fraction of frames on the modulated bootstrap sensor
never: [wall_s, calibration_s, ms_per_frame, run_wall_s, start_time, end_time, host, worker,
        attempts, traceback, record_attrs, code_version, config_yaml, label, instrument_id]
# Seed ensembles (runs whose configs differ only by the seed, >= min_seeds of them in both
# stores): their members' element-by-element differences are reported but do not regress
# (single fibers and wavelengths of a closed loop differ beyond tolerance between machines).
# Two tests regress:
# - seed by seed (paired: true): each member's run number (the mean of the outer fibers and
#   wavelengths, the band mean ...) against the same seed's in the baseline, with the variable's
#   tolerance. The seed fixes the turbulence (wfe_open_loop_nm agrees to 1e-8 between machines),
#   so one bad seed cannot hide in its ensemble's scatter. A deliberate change of the random
#   stream changes every seed: compare with a --tolerances file `ensemble: {paired: false}`
#   (means only), then bless.
# - the ensemble mean: |mean_new - mean_base| beyond both n_sigma combined standard errors
#   sqrt(se_new^2 + se_base^2) and the variable's tolerance (a shift of every seed within noise).
ensemble:
  n_sigma: 3.0
  min_seeds: 2
  paired: true
# Physical bounds [lowest, highest] (null: unbounded). Any element of an ok run of the new store
# outside them, infinite, or NaN where another seed of its config or its baseline run is finite,
# is a regression (and `show` flags the run's grid point INVALID, `bless` refuses the store).
bounds:
  rho_star:                  [0, 1]
  rho_star_mean:             [0, 1]
  rho_planet:                [0, 1]
  rho_planet_mean:           [0, 1]
  strehl:                    [0, 1]
  relative_integration_time: [0, null]
  wfe_nm:                    [0, null]
  wfe_low_order_nm:          [0, null]
  wfe_open_loop_nm:          [0, null]
  wfe_nm_t:                  [0, null]
  wfe_low_order_nm_t:        [0, null]
  mode_residual_var:         [0, null]
  hodm_clipped:              [0, null]
  n_relocks:                 [0, null]
  rwfs_modulated_fraction:   [0, 1]
