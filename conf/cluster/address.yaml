# Join a running Dask scheduler: cluster=address cluster.address=tls://HOST:PORT
# (README, "Scale-out": a CA and keys with pipelines/tls_certs, then `dask scheduler --tls-ca-file
# ca.pem --tls-cert scheduler.pem --tls-key scheduler.key`, and on every worker host
# `dask worker tls://HOST:8786 --nworkers CORES --nthreads 1 --tls-...` with worker.pem/.key).
# The workers need this package installed and, to share calibrations, one RISTRETTO_CACHE
# on a shared file system (cluster.cache_dir, or the client's RISTRETTO_CACHE).
kind: address
address: null
# this client's TLS files (PEM); null: Dask's configuration (distributed.comm.tls.*), else
# plain TCP, which any host that reaches the scheduler's port may use to run code on the cluster
tls_ca_file: null
tls_cert: null
tls_key: null
# an address that does not answer as a Dask scheduler within this time fails the sweep (exit 4)
connect_timeout_s: 30
