#!/usr/bin/env bash
# Launch recipe of the paper grid: SPEC section 7 (5 conditions x 3 airmasses x 2 loop rates
# x 2 (delay, gain) pairs = 60 runs of 5 s) at fidelity=paper, into one results store.
#
#   pipelines/launch_paper_grid.sh                      # embedded LocalCluster (one worker per core)
#   CLUSTER=slurm QUEUE=normal ACCOUNT=myproj JOBS=30 pipelines/launch_paper_grid.sh
#   CLUSTER=address ADDRESS=tls://head:8786 TLS_DIR=certs pipelines/launch_paper_grid.sh
#                       # a TLS scheduler (pipelines/tls_certs makes TLS_DIR; README "Scale-out")
#   SEEDS=1,2,3 pipelines/launch_paper_grid.sh          # an ensemble of phase-screen seeds
#
# Rerunning the same command resumes: only runs that are not in the store are computed.
# Extra arguments are passed to `ristretto-grid sweep` (Hydra overrides, --extend, --no-progress).
set -euo pipefail
cd "$(dirname "$0")/.."

STORE=${STORE:-results/paper60-paper.zarr}
CLUSTER=${CLUSTER:-local}
# Calibrations (KL basis, interaction matrices) are shared by all runs through this cache:
# on a cluster it must be on a file system every node sees.
export RISTRETTO_CACHE=${RISTRETTO_CACHE:-$HOME/.cache/ristretto_grid}

args=(grid=paper60 fidelity=paper "store=$STORE" "cluster=$CLUSTER" "cluster.cache_dir=$RISTRETTO_CACHE")
case "$CLUSTER" in
  slurm)
    args+=("cluster.n_workers=${JOBS:-30}" "cluster.slurm.walltime=${WALLTIME:-12:00:00}"
           "cluster.slurm.memory=${MEMORY:-16GB}")
    [[ -n "${QUEUE:-}" ]] && args+=("cluster.slurm.queue=$QUEUE")
    [[ -n "${ACCOUNT:-}" ]] && args+=("cluster.slurm.account=$ACCOUNT")
    ;;
  address)
    args+=("cluster.address=${ADDRESS:?set ADDRESS=tls://HOST:PORT of a running dask scheduler}")
    if [[ -n "${TLS_DIR:-}" ]]; then
      args+=("cluster.tls_ca_file=$TLS_DIR/ca.pem" "cluster.tls_cert=$TLS_DIR/client.pem"
             "cluster.tls_key=$TLS_DIR/client.key")
    fi
    ;;
  local)
    [[ -n "${WORKERS:-}" ]] && args+=("cluster.n_workers=$WORKERS")
    ;;
  *) echo "CLUSTER must be local, address or slurm" >&2; exit 2 ;;
esac
[[ -n "${SEEDS:-}" ]] && args+=("seed=$SEEDS")

rc=0
ristretto-grid sweep "${args[@]}" "$@" || rc=$?
[[ -d "$STORE" ]] && ristretto-grid status "$STORE"
exit "$rc"
