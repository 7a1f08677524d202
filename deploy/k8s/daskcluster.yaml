# A long-lived Dask cluster for mcalflow, run by the Dask operator (dask-kubernetes):
# one scheduler, `replicas` single-threaded workers (one pod each), TLS between all of
# them, inputs and outputs on the PersistentVolumeClaim mcalflow-data (pvc.yaml).
#
#   kubectl apply -f pvc.yaml -f networkpolicy.yaml -f daskcluster.yaml [-f autoscaler.yaml]
#   then, from a pod of the namespace with the same volumes (or a DaskJob, daskjob.yaml):
#   mcalflow run "/data/inputs/*.fits" --out /data/runs/run1 \
#       --scheduler tls://mcalflow-scheduler:8786 --tls-ca-file /etc/mcalflow/tls/ca.pem \
#       --tls-cert /etc/mcalflow/tls/cert.pem --tls-key /etc/mcalflow/tls/key.pem
#
# Security (deploy/README.md, "Security"): Dask has no authentication, so
# - scheduler, workers and clients talk TLS with mutual certificates from the Secret
#   mcalflow-tls (ca.pem, cert.pem, key.pem; `kubectl create secret generic mcalflow-tls
#   --from-file=...`), and DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION refuses plain tcp://;
# - the scheduler Service is ClusterIP: nothing outside the Kubernetes cluster reaches it
#   (dashboard: kubectl port-forward svc/mcalflow-scheduler 8787:8787);
# - networkpolicy.yaml admits only mcalflow's own pods and the operator;
# - workers' HTTP servers listen on their pod's loopback; pods run as the image's
#   non-root user without privileges or a service-account token.
# The scheduler's HTTP server (8787) is on the pod network because the operator scales
# through it; it is plain HTTP, and its API can retire workers (not run code).
#
# Keep spec identical to spec.cluster.spec of daskjob.yaml (tests/test_deploy.py checks).
apiVersion: kubernetes.dask.org/v1
kind: DaskCluster
metadata:
  name: mcalflow
  labels:
    app.kubernetes.io/part-of: mcalflow
spec:
  scheduler:
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: scheduler
          image: registry.example.org/mcalflow:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["dask"]
          args:
            - scheduler
            - --protocol
            - tls
            - --port
            - "8786"
            - --dashboard-address
            - ":8787"
            - --tls-ca-file
            - /etc/mcalflow/tls/ca.pem
            - --tls-cert
            - /etc/mcalflow/tls/cert.pem
            - --tls-key
            - /etc/mcalflow/tls/key.pem
          env:
            - name: DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION
              value: "True"
            # the operator scales and retires workers through the HTTP API
            # (distributed.http.scheduler.api, not on by default); its fallback, the
            # Dask RPC, cannot pass TLS
            - name: DASK_DISTRIBUTED__SCHEDULER__HTTP__ROUTES
              value: "['distributed.http.scheduler.prometheus', 'distributed.http.scheduler.info', 'distributed.http.scheduler.json', 'distributed.http.health', 'distributed.http.proxy', 'distributed.http.statics', 'distributed.http.scheduler.api']"
          ports:
            - name: tcp-comm
              containerPort: 8786
              protocol: TCP
            - name: http-dashboard
              containerPort: 8787
              protocol: TCP
          readinessProbe:
            httpGet:
              port: http-dashboard
              path: /health
            initialDelaySeconds: 5
            periodSeconds: 10
          livenessProbe:
            httpGet:
              port: http-dashboard
              path: /health
            initialDelaySeconds: 15
            periodSeconds: 20
          resources:
            requests:
              cpu: "1"
              memory: 4Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tls
              mountPath: /etc/mcalflow/tls
              readOnly: true
      volumes:
        - name: tls
          secret:
            secretName: mcalflow-tls
            defaultMode: 0440
    service:
      type: ClusterIP
      selector:
        dask.org/cluster-name: mcalflow
        dask.org/component: scheduler
      ports:
        - name: tcp-comm
          protocol: TCP
          port: 8786
          targetPort: tcp-comm
        - name: http-dashboard
          protocol: TCP
          port: 8787
          targetPort: http-dashboard
  worker:
    replicas: 4
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: registry.example.org/mcalflow:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["dask"]
          args:
            - worker
            - tls://$(MCALFLOW_CLUSTER)-scheduler:8786
            - --name
            - $(DASK_WORKER_NAME)
            - --nthreads
            - "1"
            - --nworkers
            - "1"
            - --memory-limit
            - 2GiB
            - --local-directory
            - /scratch
            - --dashboard-address
            - 127.0.0.1:8788
            - --tls-ca-file
            - /etc/mcalflow/tls/ca.pem
            - --tls-cert
            - /etc/mcalflow/tls/cert.pem
            - --tls-key
            - /etc/mcalflow/tls/key.pem
          env:
            # this pod's cluster (the operator labels every pod), so the same spec serves
            # the DaskCluster mcalflow and the cluster of a DaskJob
            - name: MCALFLOW_CLUSTER
              valueFrom:
                fieldRef:
                  fieldPath: metadata.labels['dask.org/cluster-name']
            - name: DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION
              value: "True"
            # glibc malloc of the worker processes: keep freed batch memory instead of
            # trimming at 64 KiB (~30% faster; mcalflow.pipeline.cluster.WORKER_MALLOC_ENV),
            # given to the nanny, which would otherwise override MALLOC_TRIM_THRESHOLD_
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
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "1"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tls
              mountPath: /etc/mcalflow/tls
              readOnly: true
            - name: data
              mountPath: /data
            - name: scratch
              mountPath: /scratch
      volumes:
        - name: tls
          secret:
            secretName: mcalflow-tls
            defaultMode: 0440
        - name: data
          persistentVolumeClaim:
            claimName: mcalflow-data
        - name: scratch
          emptyDir:
            sizeLimit: 10Gi
