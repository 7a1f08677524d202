# mcalflow run INPUT... --out DIR --cluster deploy/slurm/cluster.yaml
#
# A SLURM cluster started for the run by dask-jobqueue (pip install 'mcalflow[hpc]').
# Every key except kind, jobs | workers | adapt, and tls is a keyword argument of
# dask_jobqueue.SLURMCluster (its documentation lists them; '-' and '_' are the same).
# `mcalflow run` hosts the scheduler: run it where the compute nodes can reach it (a
# login node, or a small job of its own); it cancels the worker jobs when it ends, and
# re-running the same command resumes (finished parts are skipped).
#
# Added by mcalflow unless set here (see mcalflow.pipeline.jobqueue):
#   processes = cores (single-threaded workers), the worker malloc settings
#   (MALLOC_TRIM_THRESHOLD_, MALLOC_MMAP_THRESHOLD_) and one BLAS thread exported at the
#   top of every job script, the scheduler dashboard on 127.0.0.1 (a free port; the URL
#   is printed: reach it with an ssh tunnel), worker HTTP servers on loopback.
kind: slurm
jobs: 4                      # or workers: 128, or adapt: {minimum_jobs: 0, maximum_jobs: 16}

# TLS between scheduler, workers and client with certificates made in memory for this
# cluster (the CA key never touches a disk); the workers' copies go to
# shared_temp_directory (mode 0600; on a file system the compute nodes see) and are
# removed at the end. `tls: {ca_file: ca.pem, cert: cert.pem, key: key.pem}` uses your
# own; `tls: false` is plain tcp:// for a private network only.
tls: true
shared_temp_directory: ~/.cache/mcalflow/jobqueue

cores: 32                    # one single-threaded worker per core
memory: 64GB                 # per job: 2 GB per worker
walltime: "04:00:00"
job_name: mcalflow-worker
# queue: normal
# account: myproject
# interface: ib0             # the network workers and scheduler use (default: any)
local_directory: ${TMPDIR:-/tmp}  # node-local scratch for worker spill files
log_directory: mcalflow-logs
job_extra_directives:
  - --hint=nomultithread
job_script_prologue: []      # e.g. ["module load python/3.11", "source ~/venvs/mcalflow/bin/activate"]
