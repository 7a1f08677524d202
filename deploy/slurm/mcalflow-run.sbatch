#!/usr/bin/env bash
# mcalflow on a SLURM allocation: one Dask scheduler, one single-threaded worker per
# task, then `mcalflow run --scheduler`. Submit with, e.g.:
#   sbatch --nodes 4 --ntasks-per-node 32 deploy/slurm/mcalflow-run.sbatch \
#       "/data/meds/*.fits" /scratch/$USER/run1 run.yaml
#SBATCH --job-name=mcalflow
#SBATCH --time=12:00:00
#SBATCH --mem-per-cpu=2G
set -euo pipefail
inputs=$1; out=$2; config=${3:-}
mkdir -p "$out"
sched="$out/scheduler.json"
rm -f "$sched"

# workers keep freed heap memory (dask's nanny would trim it at 64 KiB, and every batch
# would page-fault its temporaries in again: ~30% slower; see
# mcalflow.pipeline.cluster.WORKER_MALLOC_ENV)
export DASK_CONFIG="$out/dask-config"
mkdir -p "$DASK_CONFIG"
cat > "$DASK_CONFIG/mcalflow-workers.yaml" <<'YAML'
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: 268435456
      MALLOC_MMAP_THRESHOLD_: 33554432
      OMP_NUM_THREADS: 1
      MKL_NUM_THREADS: 1
      OPENBLAS_NUM_THREADS: 1
YAML

# scheduler on the first node, workers everywhere (one thread each: the kernels are
# single-threaded and GalSim is not used from threads)
srun --nodes 1 --ntasks 1 --exclusive dask scheduler --scheduler-file "$sched" &
while [ ! -s "$sched" ]; do sleep 1; done
srun --ntasks "$SLURM_NTASKS" dask worker --scheduler-file "$sched" \
    --nthreads 1 --nworkers 1 --memory-limit 2GB --local-directory "${TMPDIR:-/tmp}" &

address=$(python -c "import json,sys; print(json.load(open(sys.argv[1]))['address'])" "$sched")
# a resumable run: re-submitting the same command skips finished parts
mcalflow run $inputs --out "$out" --scheduler "$address" ${config:+--config "$config"}
