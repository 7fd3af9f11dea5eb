# The empty grid of a design search's end-to-end stages: `ristretto-grid search` builds their
# runs (designs x conditions x seeds) itself and writes them with this grid name's store layout.
name: search
axes: []
overrides: []
