# One mcalflow run as a DaskJob: the Dask operator starts a cluster named after the job
# (scheduler Service mcalflow-run-scheduler, ClusterIP), then the runner pod, which runs
# `mcalflow run` against it over TLS; when the runner ends the operator deletes the
# cluster. Re-applying after a failure (kubectl delete daskjob mcalflow-run; kubectl
# apply -f daskjob.yaml) resumes: finished catalog parts are skipped.
#
#   kubectl apply -f pvc.yaml -f networkpolicy.yaml        # once (and the mcalflow-tls Secret)
#   kubectl apply -f daskjob.yaml
#   kubectl logs -f pod/mcalflow-run-runner                # the summary table at the end
#
# spec.cluster.spec is the spec of daskcluster.yaml (same image, resources, malloc
# settings, TLS and volumes; only the Service selector names this job's cluster), so the
# notes there apply. For an autoscaled job, add a DaskAutoscaler with cluster: mcalflow-run.
apiVersion: kubernetes.dask.org/v1
kind: DaskJob
metadata:
  name: mcalflow-run
  labels:
    app.kubernetes.io/part-of: mcalflow
spec:
  job:
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      initContainers:
        # the operator starts the runner with the cluster: wait (up to 10 min) until the
        # scheduler accepts connections, as `mcalflow run` gives up after 5 s
        - name: wait-for-scheduler
          image: registry.example.org/mcalflow:0.1.0
          imagePullPolicy: IfNotPresent
          command:
            - python
            - -c
            - |
              import socket, sys, time
              deadline = time.monotonic() + 600
              while True:
                  try:
                      socket.create_connection(("mcalflow-run-scheduler", 8786), 2).close()
                      break
                  except OSError as err:
                      if time.monotonic() > deadline:
                          sys.exit(f"scheduler mcalflow-run-scheduler:8786 not ready: {err}")
                      time.sleep(2)
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              memory: 128Mi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
      containers:
        - name: runner
          image: registry.example.org/mcalflow:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["mcalflow"]
          args:
            - run
            - /data/inputs/*.fits
            - --out
            - /data/runs/run1
            - --scheduler
            - tls://mcalflow-run-scheduler:8786
            - --tls-ca-file
            - /etc/mcalflow/tls/ca.pem
            - --tls-cert
            - /etc/mcalflow/tls/cert.pem
            - --tls-key
            - /etc/mcalflow/tls/key.pem
            - --no-progress
          env:
            - name: DASK_DISTRIBUTED__COMM__REQUIRE_ENCRYPTION
              value: "True"
          resources:
            # the driver plans from file headers, warms the numba kernels (from the
            # image's cache) and adds sums: small and independent of the objects
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              memory: 4Gi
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
      volumes:
        - name: tls
          secret:
            secretName: mcalflow-tls
            defaultMode: 0440
        - name: data
          persistentVolumeClaim:
            claimName: mcalflow-data
  cluster:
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
            dask.org/cluster-name: mcalflow-run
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
