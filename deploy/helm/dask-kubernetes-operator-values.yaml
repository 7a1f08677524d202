# Values for the Dask operator chart, which runs the controller of the DaskCluster,
# DaskJob and DaskAutoscaler resources in deploy/k8s (the chart also installs their CRDs):
#
#   helm repo add dask https://helm.dask.org && helm repo update
#   helm install dask-operator dask/dask-kubernetes-operator \
#       --namespace dask-operator --create-namespace \
#       -f deploy/helm/dask-kubernetes-operator-values.yaml
#
# The clusters' own settings (the mcalflow image, worker resources, the malloc
# environment, TLS, volumes) are in the DaskCluster / DaskJob manifests of deploy/k8s,
# not in this chart; deploy/helm/dask-values.yaml carries the same settings for the
# `dask` chart. deploy/k8s/networkpolicy.yaml admits this operator to the schedulers'
# HTTP port by the namespace (dask-operator) and the pod label below
# (app.kubernetes.io/name: dask-kubernetes-operator, the chart's name).
image:
  pullPolicy: IfNotPresent
rbac:
  create: true
  cluster: true        # watch DaskClusters in every namespace (kopfArgs below)
kopfArgs:
  - --all-namespaces
# the chart's defaults already drop every capability, run as non-root with a read-only
# root file system; add the runtime's seccomp profile and fixed resources
podSecurityContext:
  runAsNonRoot: true
  seccompProfile:
    type: RuntimeDefault
securityContext:
  capabilities:
    drop:
      - ALL
  runAsNonRoot: true
  runAsUser: 1000
  allowPrivilegeEscalation: false
  readOnlyRootFilesystem: true
resources:
  requests:
    cpu: 100m
    memory: 256Mi
  limits:
    memory: 512Mi
metrics:
  scheduler:
    enabled: false     # a ServiceMonitor would scrape the schedulers' HTTP port
  worker:
    enabled: false     # the workers' HTTP servers are on loopback
