# Namespace objects the GAC-QD KubeRay manifests share: apply once per namespace, before
# kuberay-raycluster.yaml, kuberay-rayjob.yaml or kuberay-archive.yaml.
#
#   kubectl create secret generic gacqd-ray-token --from-literal=auth_token="$(openssl rand -hex 32)"
#   kubectl create secret generic gacqd-archive-token --from-literal=token="$(openssl rand -hex 32)"
#   kubectl apply -f deploy/kuberay-common.yaml
#
# The Secrets are created on the command line so that no token is ever written into a file in git.
# See docs/deployment.md. Schema-checked here by parsing only; never applied to a real cluster.
---
# /data (run directories, a served archive) and /cache (the JAX compile cache, GACQD_JAX_CACHE=/cache/jax)
# on one volume, mounted with subPath by the head, the workers and the archive service. ReadWriteMany
# (EFS, Filestore, Azure Files, NFS, CephFS) lets Pods on different nodes share it; with only
# ReadWriteOnce, keep the mounts on the head Pod and drop them from the worker groups (each worker
# then compiles into its own emptyDir cache).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: gacqd-data
  labels:
    app.kubernetes.io/part-of: gacqd
spec:
  accessModes: ["ReadWriteMany"]
  # storageClassName: efs-sc                     # FILL IN: a ReadWriteMany storage class of your cluster
  resources:
    requests:
      storage: 100Gi
---
# Ray's ports (GCS 6379, dashboard and job server 8265, client 10001, object/node managers, workers)
# accept connections only from the namespace's GAC-QD Pods (Ray nodes, the RayJob submitter, the
# archive service) and from the KubeRay operator, which polls the dashboard of a RayJob's cluster.
# Takes effect only where the cluster's network plugin enforces NetworkPolicy. kubectl port-forward
# and exec go through the kubelet and keep working.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: gacqd-ray
  labels:
    app.kubernetes.io/part-of: gacqd
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/part-of: gacqd
      app.kubernetes.io/component: ray
  policyTypes: ["Ingress"]
  ingress:
    - from:
        - podSelector:
            matchLabels:
              app.kubernetes.io/part-of: gacqd
    - from:
        - namespaceSelector:
            matchLabels:
              kubernetes.io/metadata.name: kuberay-operator   # FILL IN: the operator's namespace
      ports:
        - protocol: TCP
          port: 8265
