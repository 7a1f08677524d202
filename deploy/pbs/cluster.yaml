# mcalflow run INPUT... --out DIR --cluster deploy/pbs/cluster.yaml
#
# A PBS (PBS Pro / OpenPBS / Torque) cluster started for the run by dask-jobqueue
# (pip install 'mcalflow[hpc]'). Every key except kind, jobs | workers | adapt, and tls
# is a keyword argument of dask_jobqueue.PBSCluster. As for SLURM
# (deploy/slurm/cluster.yaml): `mcalflow run` hosts the scheduler and cancels the jobs
# when it ends; mcalflow adds processes = cores, the worker malloc settings, loopback
# dashboards and TLS unless this file sets them.
kind: pbs
workers: 96                  # 3 jobs of 32 workers; or jobs: 3, or adapt: {...}

tls: true                    # certificates made for this cluster (see the SLURM file)
shared_temp_directory: ~/.cache/mcalflow/jobqueue

cores: 32
memory: 64GB
walltime: "04:00:00"
job_name: mcalflow-worker
resource_spec: select=1:ncpus=32:mem=64GB
# queue: workq
# account: myproject
# interface: ib0
local_directory: ${TMPDIR:-/tmp}
log_directory: mcalflow-logs
job_extra_directives:
  - -j oe
job_script_prologue: []      # e.g. ["module load python/3.11", "source ~/venvs/mcalflow/bin/activate"]
