# dask-jobqueue SLURMCluster: n_workers jobs, each one single-threaded worker.
# cluster=slurm cluster.slurm.queue=normal cluster.slurm.account=myproj cluster.n_workers=30
# cluster.cache_dir should be on a file system shared by the nodes. The sweep fails (exit 4)
# when sbatch refuses the jobs or no worker joined within slurm.wait_s seconds.
kind: slurm
n_workers: 10
slurm:
  cores: 1
  memory: 8GB
  walltime: "04:00:00"
  wait_s: 900
