#!/usr/bin/env bash
# mcalflow on a SLURM allocation: one Dask scheduler, one single-threaded worker per
# task, then `mcalflow run --scheduler`. Submit with, e.g.:
#   sbatch --nodes 4 --ntasks-per-node 32 deploy/slurm/mcalflow-run.sbatch \
#       "/data/meds/*.fits" /scratch/$USER/run1 run.yaml
#
# Security (see deploy/README.md): Dask's comms have no authentication, and anyone who
# can open a connection to a scheduler can run code as you on every worker. So the
# scheduler, workers and client talk TLS with mutual certificates:
#   MCALFLOW_TLS_DIR unset    a CA and a certificate made for this job (openssl) in
#                             OUT/tls, readable by you only; the CA key is deleted
#   MCALFLOW_TLS_DIR=DIR      DIR/ca.pem, DIR/cert.pem, DIR/key.pem (your own certificates)
#   MCALFLOW_TLS_DIR=none     plain tcp://, unauthenticated (a private network only)
# The scheduler's dashboard listens on 127.0.0.1:8787 of its node (reach it with the ssh
# tunnel printed below); MCALFLOW_DASHBOARD_ADDRESS=HOST:PORT chooses otherwise.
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
# mcalflow.pipeline.cluster.WORKER_MALLOC_ENV), and Dask's housekeeping is slowed for
# long single-threaded tasks (no statistical profiler, a 1 s event loop tick: ~5% of
# each worker's core otherwise; mcalflow.pipeline.cluster.HOUSEKEEPING)
export DASK_CONFIG="$out/dask-config"
mkdir -p "$DASK_CONFIG"
cat > "$DASK_CONFIG/mcalflow-workers.yaml" <<'YAML'
distributed:
  admin:
    tick:
      interval: 1s
    system-monitor:
      interval: 5s
  worker:
    profile:
      enabled: false
    memory:
      monitor-interval: 1s
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: 268435456
      MALLOC_MMAP_THRESHOLD_: 33554432
      OMP_NUM_THREADS: 1
      MKL_NUM_THREADS: 1
      OPENBLAS_NUM_THREADS: 1
YAML

# a CA and one certificate for the scheduler, the workers and the client of this job:
# all are your processes. The CA key is deleted once it has signed, so nothing else
# can be admitted; the directory is on the shared file system the workers read.
make_job_certificates() {
    local dir=$1 ec=(-newkey ec -pkeyopt ec_paramgen_curve:prime256v1 -nodes)
    ( umask 077
      rm -rf "$dir"; mkdir -p "$dir"
      openssl req -x509 "${ec[@]}" -days 30 -subj "/CN=mcalflow job ${SLURM_JOB_ID:-0} CA" \
          -addext "basicConstraints=critical,CA:TRUE" \
          -addext "keyUsage=critical,keyCertSign" \
          -keyout "$dir/ca-key.pem" -out "$dir/ca.pem" 2>/dev/null
      openssl req "${ec[@]}" -subj "/CN=mcalflow job ${SLURM_JOB_ID:-0}" \
          -keyout "$dir/key.pem" -out "$dir/cert.csr" 2>/dev/null
      printf 'basicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n' \
          > "$dir/cert.ext"
      openssl x509 -req -in "$dir/cert.csr" -CA "$dir/ca.pem" -CAkey "$dir/ca-key.pem" \
          -set_serial "0x$(openssl rand -hex 16)" -days 30 -extfile "$dir/cert.ext" \
          -out "$dir/cert.pem" 2>/dev/null
      rm -f "$dir/ca-key.pem" "$dir/cert.csr" "$dir/cert.ext" )
}

tls_dir=${MCALFLOW_TLS_DIR:-}
tls=()         # --tls-* options, the same for scheduler, workers and `mcalflow run`
protocol=()
if [ "$tls_dir" = none ]; then
    echo "mcalflow: warning: TLS off (MCALFLOW_TLS_DIR=none): the scheduler accepts any" \
         "connection, unauthenticated" >&2
else
    if [ -z "$tls_dir" ]; then
        tls_dir="$out/tls"
        make_job_certificates "$tls_dir"
    fi
    for f in ca.pem cert.pem key.pem; do
        [ -r "$tls_dir/$f" ] || { echo "mcalflow: error: $tls_dir/$f not readable" >&2; exit 2; }
    done
    tls=(--tls-ca-file "$tls_dir/ca.pem" --tls-cert "$tls_dir/cert.pem"
         --tls-key "$tls_dir/key.pem")
    protocol=(--protocol tls)
fi
dashboard=${MCALFLOW_DASHBOARD_ADDRESS:-127.0.0.1:8787}
case $dashboard in
    127.*|localhost:*|"[::1]:"*) ;;
    *) echo "mcalflow: warning: the dashboard at $dashboard answers on the scheduler's" \
            "network without authentication" >&2 ;;
esac

# scheduler on the first node, workers everywhere (one thread each: the kernels are
# single-threaded and GalSim is not used from threads). The comms listen on the nodes'
# network (workers of other nodes connect, with certificates); the HTTP servers
# (dashboards, metrics) of scheduler and workers are unauthenticated, so on loopback.
# ${a[@]+"${a[@]}"} expands an empty array under `set -u` in bash < 4.4 too.
srun --nodes 1 --ntasks 1 --exclusive dask scheduler --scheduler-file "$sched" \
    --dashboard-address "$dashboard" ${protocol[@]+"${protocol[@]}"} ${tls[@]+"${tls[@]}"} &
scheduler_pid=$!
while [ ! -s "$sched" ]; do
    if ! kill -0 "$scheduler_pid" 2>/dev/null; then
        echo "mcalflow: error: the scheduler exited (see its log above)" >&2; exit 1
    fi
    sleep 1
done
srun --ntasks "$SLURM_NTASKS" dask worker --scheduler-file "$sched" \
    --nthreads 1 --nworkers 1 --memory-limit 2GB --local-directory "${TMPDIR:-/tmp}" \
    --dashboard-address 127.0.0.1:0 ${tls[@]+"${tls[@]}"} &

address=$(python -c "import json,sys; print(json.load(open(sys.argv[1]))['address'])" "$sched")
host=${address#*://}; host=${host%:*}
echo "mcalflow: scheduler $address; dashboard $dashboard on $host" \
     "(from your machine: ssh -L 8787:$dashboard $host, then http://localhost:8787)" >&2
# a resumable run: re-submitting the same command skips finished parts
mcalflow run $inputs --out "$out" --scheduler "$address" ${tls[@]+"${tls[@]}"} \
    ${config:+--config "$config"}
