# Values for the `dask` Helm chart (a plain scheduler Deployment + worker Deployment),
# with the settings of deploy/k8s/daskcluster.yaml: the mcalflow image, one
# single-threaded worker per pod with 1 CPU and 2 GiB, the workers' malloc environment,
# TLS from the Secret mcalflow-tls, the inputs/outputs volume mcalflow-data, a
# ClusterIP scheduler Service, and no bundled Jupyter (its default password is public).
#
#   helm repo add dask https://helm.dask.org && helm repo update
#   helm install mcalflow dask/dask -f deploy/helm/dask-values.yaml
#   # then, from a pod of the namespace with the same Secret and volume:
#   mcalflow run "/data/inputs/*.fits" --out /data/runs/run1 \
#       --scheduler tls://mcalflow-dask-scheduler:8786 --tls-ca-file ... --tls-cert ... --tls-key ...
#
# The chart mounts no volumes into the scheduler, so its TLS certificate and key come
# from the Secret as environment variables holding the PEM text (Dask's
# distributed.comm.tls.* settings accept PEM text as well as file names); the workers
# get them the same way. The chart's scheduler command is `dask-scheduler` and its
# worker command `dask-worker`: the mcalflow image's entrypoint runs them as
# `dask scheduler` / `dask worker`. Workers address the scheduler as
# mcalflow-dask-scheduler:8786 (release name + chart name) with the default scheme
# tls. Scaling is by worker.replicas (no operator, no autoscaler with this chart).
scheduler:
  image:
    repository: registry.example.org/mcalflow
    tag: "0.1.0"
    pullPolicy: IfNotPresent
  serviceType: ClusterIP     # never LoadBalancer / NodePort: Dask has no authentication
  servicePort: 8786
  extraArgs:
    - --protocol
    - tls
  env:
    - name: DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION
      value: "True"
    - name: DASK_DISTRIBUTED__COMM__TLS__CA_FILE
      valueFrom:
        secretKeyRef:
          name: mcalflow-tls
          key: ca.pem
    - name: DASK_DISTRIBUTED__COMM__TLS__SCHEDULER__CERT
      valueFrom:
        secretKeyRef:
          name: mcalflow-tls
          key: cert.pem
    - name: DASK_DISTRIBUTED__COMM__TLS__SCHEDULER__KEY
      valueFrom:
        secretKeyRef:
          name: mcalflow-tls
          key: key.pem
  resources:
    requests:
      cpu: "1"
      memory: 4Gi
    limits:
      cpu: "2"
      memory: 4Gi
  securityContext:
    runAsNonRoot: true
    runAsUser: 10001
    runAsGroup: 10001
    fsGroup: 10001
    seccompProfile:
      type: RuntimeDefault
  readinessProbe:
    httpGet:
      path: /health
      port: 8787
    initialDelaySeconds: 5
    periodSeconds: 10
  livenessProbe:
    httpGet:
      path: /health
      port: 8787
    initialDelaySeconds: 15
    periodSeconds: 20

webUI:
  ingress:
    enabled: false           # dashboard: kubectl port-forward svc/mcalflow-dask-scheduler 8787:80

worker:
  image:
    repository: registry.example.org/mcalflow
    tag: "0.1.0"
    pullPolicy: IfNotPresent
    dask_worker: dask-worker
  replicas: 4
  threads_per_worker: 1
  resources:
    requests:
      cpu: "1"
      memory: 2Gi
    limits:
      cpu: "1"
      memory: 2Gi
  extraArgs:
    - --nworkers
    - "1"
    - --local-directory
    - /scratch
    - --dashboard-address    # the worker's HTTP server on its pod's loopback
    - 127.0.0.1:8790
  env:
    - name: DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION
      value: "True"
    - name: DASK_DISTRIBUTED__COMM__DEFAULT_SCHEME
      value: tls
    - name: DASK_DISTRIBUTED__COMM__TLS__CA_FILE
      valueFrom:
        secretKeyRef:
          name: mcalflow-tls
          key: ca.pem
    - name: DASK_DISTRIBUTED__COMM__TLS__WORKER__CERT
      valueFrom:
        secretKeyRef:
          name: mcalflow-tls
          key: cert.pem
    - name: DASK_DISTRIBUTED__COMM__TLS__WORKER__KEY
      valueFrom:
        secretKeyRef:
          name: mcalflow-tls
          key: key.pem
    # as in deploy/k8s/daskcluster.yaml (mcalflow.pipeline.cluster.WORKER_MALLOC_ENV)
    - name: DASK_DISTRIBUTED__NANNY__PRE_SPAWN_ENVIRON
      value: "{'MALLOC_TRIM_THRESHOLD_': 268435456, 'MALLOC_MMAP_THRESHOLD_': 33554432, 'OMP_NUM_THREADS': 1, 'MKL_NUM_THREADS': 1, 'OPENBLAS_NUM_THREADS': 1}"
    # Dask's housekeeping slowed for long single-threaded tasks: no statistical
    # profiler, a 1 s event-loop tick (~5% of each worker's core otherwise;
    # mcalflow.pipeline.cluster.HOUSEKEEPING)
    - name: DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED
      value: "False"
    - name: DASK_DISTRIBUTED__ADMIN__TICK__INTERVAL
      value: "1s"
    - name: DASK_DISTRIBUTED__ADMIN__SYSTEM_MONITOR__INTERVAL
      value: "5s"
    - name: DASK_DISTRIBUTED__WORKER__MEMORY__MONITOR_INTERVAL
      value: "1s"
  mounts:
    volumes:
      - name: data
        persistentVolumeClaim:
          claimName: mcalflow-data
      - name: scratch
        emptyDir:
          sizeLimit: 10Gi
    volumeMounts:
      - name: data
        mountPath: /data
      - name: scratch
        mountPath: /scratch
  securityContext:
    runAsNonRoot: true
    runAsUser: 10001
    runAsGroup: 10001
    fsGroup: 10001
    seccompProfile:
      type: RuntimeDefault

jupyter:
  enabled: false
