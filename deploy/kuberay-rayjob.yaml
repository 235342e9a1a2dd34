# One GAC-QD run as a KubeRay RayJob: KubeRay creates the cluster below, submits the entrypoint to
# its head once the head is ready, and deletes the cluster when the run ends. The run directory
# (metrics, checkpoints, the embedded archive, plots) stays on the gacqd-data volume.
#
#   kubectl apply -f deploy/kuberay-common.yaml       # the PVC and NetworkPolicy; Secrets first (see there)
#   kubectl apply -f deploy/kuberay-rayjob.yaml
#   kubectl get rayjob gacqd-pga-me-td3-ant           # JOB STATUS / DEPLOYMENT STATUS
#   kubectl logs -f job/gacqd-pga-me-td3-ant          # the submitter follows the run's output
#
# A second apply of the same entrypoint fails at once: the run directory already holds a run. To
# continue an interrupted run, delete the RayJob and apply it with the entrypoint's last words
# replaced by `gacqd resume /data/runs/pga-me-td3_ant_uni_s0 --address auto --quiet`.
#
# Needs KubeRay 1.6 or newer (authOptions with secretName), the NVIDIA device plugin on the GPU nodes
# and the gacqd image built with ACCELERATOR=cuda12. Parsed and key-checked here, never applied to a
# real cluster. Values marked FILL IN have no default.
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: gacqd-pga-me-td3-ant
  labels:
    app.kubernetes.io/part-of: gacqd
spec:
  # The entrypoint runs on the head, where `--address auto` finds the cluster. KubeRay's submitter
  # passes it through a shell (`ray job submit ... -- ENTRYPOINT`), so it is one plain command:
  # wait_for_cluster.py waits for all 8 GPUs to join (placement is decided from the GPUs present at
  # start) and then becomes `gacqd run`. The learner takes one GPU, each of the 7 evaluator workers one.
  entrypoint: >-
    python /opt/gacqd/deploy/wait_for_cluster.py --gpus 8 --timeout 1800 --
    gacqd run --preset pga-me-td3 --task ant_uni --address auto
    --set evaluation.num_workers=7 --run-dir /data/runs/pga-me-td3_ant_uni_s0 --quiet
  # With the remote archive service of kuberay-archive.yaml instead of the embedded one (the token is
  # single-quoted so that it is filled in on the head from GACQD_ARCHIVE_TOKEN, never written here):
  # entrypoint: >-
  #   python /opt/gacqd/deploy/wait_for_cluster.py --gpus 8 --timeout 1800 --expand-env --
  #   gacqd run --preset pga-me-td3 --task ant_uni --address auto
  #   --archive gacqd-archive:50051 --token '$GACQD_ARCHIVE_TOKEN'
  #   --set evaluation.num_workers=7 --run-dir /data/runs/pga-me-td3_ant_uni_s0 --quiet
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 600                    # keep the finished cluster 10 minutes for inspection
  # activeDeadlineSeconds: 86400                  # a hard wall-clock limit; `--time-limit 21h` ends cleanly
  submitterPodTemplate:
    metadata:
      labels:
        app.kubernetes.io/part-of: gacqd          # lets it through the gacqd-ray NetworkPolicy
        app.kubernetes.io/component: ray-submitter
    spec:
      restartPolicy: Never
      containers:
        # KubeRay supplies the command (`ray job submit ...`) and the Ray token; no command here.
        - name: ray-job-submitter
          image: REGISTRY/gacqd:0.1.0-cuda12      # FILL IN: the same image as the cluster
          resources:
            requests:
              cpu: 200m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
  rayClusterSpec:
    rayVersion: "2.61.0"
    authOptions:
      mode: token
      secretName: gacqd-ray-token
    headGroupSpec:
      serviceType: ClusterIP
      rayStartParams:
        dashboard-host: "0.0.0.0"                 # for the submitter and the operator; token required
        object-store-memory: "4294967296"
      template:
        metadata:
          labels:
            app.kubernetes.io/part-of: gacqd
            app.kubernetes.io/component: ray
        spec:
          containers:
            - name: ray-head
              image: REGISTRY/gacqd:0.1.0-cuda12  # FILL IN
              imagePullPolicy: IfNotPresent
              env:
                - name: RAY_USAGE_STATS_ENABLED
                  value: "0"
                - name: GACQD_JAX_CACHE
                  value: /cache/jax
                - name: GACQD_ARCHIVE_TOKEN       # only read by the remote-archive entrypoint
                  valueFrom:
                    secretKeyRef:
                      name: gacqd-archive-token
                      key: token
                      optional: true
              ports:
                - containerPort: 6379
                  name: gcs-server
                - containerPort: 8265
                  name: dashboard
                - containerPort: 10001
                  name: client
              resources:                          # FILL IN: what one GPU node of yours offers
                requests:
                  cpu: "7"
                  memory: 28Gi
                  nvidia.com/gpu: 1
                limits:
                  cpu: "7"
                  memory: 28Gi
                  nvidia.com/gpu: 1
              securityContext:
                allowPrivilegeEscalation: false
              volumeMounts:
                - name: data
                  mountPath: /data
                  subPath: data
                - name: data
                  mountPath: /cache
                  subPath: cache
                - name: dshm
                  mountPath: /dev/shm
          volumes:
            - name: data
              persistentVolumeClaim:
                claimName: gacqd-data
            - name: dshm
              emptyDir:
                medium: Memory
                sizeLimit: 5Gi
          # tolerations:
          #   - key: nvidia.com/gpu
          #     operator: Exists
          #     effect: NoSchedule
    workerGroupSpecs:
      - groupName: gpu
        replicas: 7
        minReplicas: 7
        maxReplicas: 7
        rayStartParams:
          object-store-memory: "4294967296"
        template:
          metadata:
            labels:
              app.kubernetes.io/part-of: gacqd
              app.kubernetes.io/component: ray
          spec:
            containers:
              - name: ray-worker
                image: REGISTRY/gacqd:0.1.0-cuda12  # FILL IN
                imagePullPolicy: IfNotPresent
                env:
                  - name: RAY_USAGE_STATS_ENABLED
                    value: "0"
                  - name: GACQD_JAX_CACHE
                    value: /cache/jax
                resources:
                  requests:
                    cpu: "7"
                    memory: 28Gi
                    nvidia.com/gpu: 1
                  limits:
                    cpu: "7"
                    memory: 28Gi
                    nvidia.com/gpu: 1
                securityContext:
                  allowPrivilegeEscalation: false
                volumeMounts:
                  - name: data
                    mountPath: /cache
                    subPath: cache
                  - name: dshm
                    mountPath: /dev/shm
            volumes:
              - name: data
                persistentVolumeClaim:
                  claimName: gacqd-data
              - name: dshm
                emptyDir:
                  medium: Memory
                  sizeLimit: 5Gi
            # tolerations:
            #   - key: nvidia.com/gpu
            #     operator: Exists
            #     effect: NoSchedule
