# Let the Dask operator size the worker group of the DaskCluster `mcalflow`
# (daskcluster.yaml) between minimum and maximum: it asks the scheduler's HTTP API
# (/api/v1/adaptive_target, enabled in the scheduler's env) how many workers the queued
# tasks want, and retires idle workers gracefully. spec.worker.replicas of the cluster
# is then managed by the autoscaler. For the cluster of a DaskJob use its name
# (mcalflow-run). One worker = one pod = one core.
apiVersion: kubernetes.dask.org/v1
kind: DaskAutoscaler
metadata:
  name: mcalflow
  labels:
    app.kubernetes.io/part-of: mcalflow
spec:
  cluster: mcalflow
  minimum: 1
  maximum: 64
