# Join a running Dask scheduler: cluster=address cluster.address=tcp://HOST:PORT
# (start one with `dask scheduler`, and on every worker host
# `dask worker tcp://HOST:8786 --nworkers CORES --nthreads 1`; README, "Scale-out").
# The workers need this package installed and, to share calibrations, one RISTRETTO_CACHE
# on a shared file system (cluster.cache_dir, or the client's RISTRETTO_CACHE).
kind: address
address: null
