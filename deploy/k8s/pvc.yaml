# Inputs and outputs of mcalflow runs, shared by the job runner and every worker:
# /data/inputs (MEDS files, Zarr stores), /data/runs (run directories: catalog parts,
# sums, summary). Workers read their own parts and write them atomically, so the volume
# must be mounted by many pods at once: ReadWriteMany (NFS, CephFS, EFS, Filestore, ...).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: mcalflow-data
  labels:
    app.kubernetes.io/part-of: mcalflow
spec:
  accessModes:
    - ReadWriteMany
  # storageClassName: nfs-client     # a ReadWriteMany class of your cluster
  resources:
    requests:
      storage: 1Ti
