# Embedded Dask LocalCluster: one single-threaded worker process per core (n_workers: null).
# Every run executes in a child process of its worker (isolation), so a simulation that holds
# the GIL for minutes never blocks the worker's heartbeats. Schema: config.ClusterConfig.
kind: local
n_workers: null
# Dask dashboard of the embedded cluster: null = a free port (its link is printed when the
# sweep starts); ":8787" for a fixed port. Its plots need bokeh (pip install -e ".[dashboard]").
dashboard_address: null
