# A standalone GAC-QD archive service in Kubernetes: `gacqd archive serve` on the shared volume,
# reachable in the namespace as gacqd-archive:50051, a bearer token required (Secret
# gacqd-archive-token, key token: see kuberay-common.yaml). Runs use it with
# `--archive gacqd-archive:50051 --token ...` (kuberay-rayjob.yaml shows the entrypoint); the
# embedded archive of `gacqd run` is only ever on 127.0.0.1 inside the coordinator.
#
#   kubectl apply -f deploy/kuberay-common.yaml
#   kubectl apply -f deploy/kuberay-archive.yaml
#   kubectl port-forward svc/gacqd-archive 50051:50051 &
#   gacqd archive metrics --address 127.0.0.1:50051 --token "$(kubectl get secret gacqd-archive-token \
#       -o jsonpath='{.data.token}' | base64 -d)"
#
# An archive holds one task, one episode length and the policy definition `gacqd archive serve`
# gives new archives (the deterministic [64, 64] policy of the pga-me-td3, map-elites and td3
# presets); `gacqd run` checks all three at start and refuses a mismatch. One writer only: the
# Deployment has one replica and the Recreate strategy, so two servers never share a journal.
# Parsed and key-checked here, never applied to a real cluster. FILL IN marks values to choose.
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: gacqd-archive
  labels:
    app.kubernetes.io/part-of: gacqd
    app.kubernetes.io/component: archive
spec:
  replicas: 1
  strategy:
    type: Recreate
  selector:
    matchLabels:
      app.kubernetes.io/part-of: gacqd
      app.kubernetes.io/component: archive
  template:
    metadata:
      labels:
        app.kubernetes.io/part-of: gacqd
        app.kubernetes.io/component: archive
    spec:
      # SIGTERM drains in-flight calls and writes a snapshot; leave it the time to do so.
      terminationGracePeriodSeconds: 60
      containers:
        - name: archive
          image: REGISTRY/gacqd:0.1.0-cpu         # FILL IN: the CPU image is enough (deploy/Dockerfile)
          imagePullPolicy: IfNotPresent
          # The image's entrypoint runs `gacqd ARGS`; Kubernetes fills in $(GACQD_ARCHIVE_TOKEN).
          args:
            - archive
            - serve
            - --task
            - ant_uni                             # FILL IN: the task of the runs that will use it
            - --episode-length
            - "1000"                              # must equal the runs' task.episode_length
            - --cvt
            - "1024"
            - --dir
            - /data/archive/ant_uni
            - --host
            - 0.0.0.0
            - --port
            - "50051"
            - --token
            - $(GACQD_ARCHIVE_TOKEN)
            # TLS for clients outside the cluster (`gacqd archive ... --tls-ca`): mount a
            # kubernetes.io/tls Secret at /tls and add the two lines below. `gacqd run --archive`
            # speaks plaintext, so an archive that runs write to stays without TLS, inside the
            # NetworkPolicy below; the gRPC readinessProbe needs plaintext too (drop it with TLS).
            # - --tls-cert
            # - /tls/tls.crt
            # - --tls-key
            # - /tls/tls.key
          env:
            - name: GACQD_ARCHIVE_TOKEN
              valueFrom:
                secretKeyRef:
                  name: gacqd-archive-token
                  key: token
          ports:
            - containerPort: 50051
              name: grpc
          # grpc.health.v1.Health/Check needs no token; Kubernetes 1.24+ probes gRPC natively.
          readinessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 10
            periodSeconds: 10
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 60
            periodSeconds: 20
          resources:
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          securityContext:
            allowPrivilegeEscalation: false
          volumeMounts:
            - name: data
              mountPath: /data
              subPath: data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: gacqd-data
---
apiVersion: v1
kind: Service
metadata:
  name: gacqd-archive
  labels:
    app.kubernetes.io/part-of: gacqd
    app.kubernetes.io/component: archive
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/part-of: gacqd
    app.kubernetes.io/component: archive
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
---
# Only the namespace's GAC-QD Pods (the Ray head, where the coordinator runs) and Pods labelled
# gacqd-archive-client=true may connect; the token is still required.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: gacqd-archive
  labels:
    app.kubernetes.io/part-of: gacqd
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/part-of: gacqd
      app.kubernetes.io/component: archive
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/part-of: gacqd
        - podSelector:
            matchLabels:
              gacqd-archive-client: "true"
      ports:
        - protocol: TCP
          port: 50051
