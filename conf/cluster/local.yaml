# Embedded Dask LocalCluster: one single-threaded worker process per core (n_workers: null).
# Every run executes in a child process of its worker (isolation), so a simulation that holds
# the GIL for minutes never blocks the worker's heartbeats. Schema: config.ClusterConfig.
kind: local
n_workers: null
# The embedded cluster listens on 127.0.0.1 only and speaks TLS with keys made for it when it
# starts, so no other user of the host can join it (README, "Execution").
# Dask dashboard of the embedded cluster: null = a free port (its link is printed when the
# sweep starts); ":8787" for a fixed port (on 127.0.0.1; "0.0.0.0:8787": every interface).
# Its plots need bokeh (pip install -e ".[dashboard]").
dashboard_address: null
