# Who may open connections to mcalflow's Dask pods (needs a CNI that enforces
# NetworkPolicy: Calico, Cilium, ...). Dask has no authentication: the comm ports take
# TLS connections with a certificate of the mcalflow CA only, and this policy keeps
# everything else in the cluster away from them and from the scheduler's HTTP server.
#
# - pods of mcalflow (scheduler, workers, job runner: label app.kubernetes.io/part-of,
#   set on the DaskCluster / DaskJob and copied by the operator to every pod) reach
#   each other on any port (workers listen on random ports);
# - the Dask operator reaches the scheduler's HTTP port 8787 (it scales and retires
#   workers through the scheduler's HTTP API); namespace dask-operator as in the
#   README's `helm install`;
# - nothing else: no Ingress, no LoadBalancer. For the dashboard use
#   `kubectl port-forward svc/mcalflow-scheduler 8787:8787` (not subject to this policy).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: mcalflow-dask
  labels:
    app.kubernetes.io/part-of: mcalflow
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/part-of: mcalflow
  policyTypes:
    - Ingress
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/part-of: mcalflow
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: dask-operator
          podSelector:
            matchLabels:
              app.kubernetes.io/name: dask-kubernetes-operator
      ports:
        - protocol: TCP
          port: 8787
