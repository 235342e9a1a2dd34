"""Offline checks of the deploy/ configs: they parse, have the keys their schemas need, and agree.

    .venv/bin/python deploy/check_configs.py

- ray-cluster.yaml against the cluster launcher's own JSON schema (ray/autoscaler/ray-schema.json of
  the installed Ray, through ray.autoscaler's validate_config, before and after its defaults are filled in);
- the KubeRay manifests (RayCluster, RayJob) and the Kubernetes objects beside them for the fields
  KubeRay and Kubernetes require (apiVersion ray.io/v1, headGroupSpec / workerGroupSpecs, string-valued
  rayStartParams, the entrypoint, GPU limits, selectors that match their Pods);
- that they agree with each other and with gacqd: one image, the installed Ray version, the PVC and
  Secret names, and a GPU count in each entrypoint equal to the GPUs the cluster declares, with
  evaluation.num_workers = GPUs - 1 (the learner takes one GPU, each worker one).

Nothing is sent anywhere: no cloud, no Kubernetes API. Exits 1 listing every problem found.
"""

from __future__ import annotations

import copy
import os
import re
import sys

import yaml

DEPLOY = os.path.dirname(os.path.abspath(__file__))
problems: list[str] = []


def check(ok: bool, message: str) -> bool:
    if not ok:
        problems.append(message)
    return ok


def load(name: str) -> list[dict]:
    with open(os.path.join(DEPLOY, name)) as f:
        docs = [d for d in yaml.safe_load_all(f) if d is not None]
    check(bool(docs), f"{name}: no YAML documents")
    return docs


def gpus_in(entrypoint: str) -> tuple[int | None, int | None]:
    gpus = re.search(r"--gpus\s+(\d+)", entrypoint)
    workers = re.search(r"evaluation\.num_workers=(\d+)", entrypoint)
    return (int(gpus.group(1)) if gpus else None, int(workers.group(1)) if workers else None)


# ---- the Ray cluster launcher -------------------------------------------------------------------

def check_ray_cluster() -> None:
    from ray.autoscaler._private.util import prepare_config, validate_config

    name = "ray-cluster.yaml"
    (config,) = load(name)
    for key in ("cluster_name", "provider", "available_node_types", "head_node_type", "docker",
                "setup_commands", "head_start_ray_commands", "worker_start_ray_commands"):
        check(key in config, f"{name}: no {key}")
    try:
        validate_config(copy.deepcopy(config))
        validate_config(prepare_config(copy.deepcopy(config)))
    except Exception as err:  # noqa: BLE001 - jsonschema.ValidationError or ValueError, with the path in the message
        check(False, f"{name}: Ray's schema: {type(err).__name__}: {str(err).splitlines()[0]}")
    types = config.get("available_node_types", {})
    check(config.get("head_node_type") in types, f"{name}: head_node_type is not one of available_node_types")
    check(bool(config.get("docker", {}).get("image")), f"{name}: docker.image is empty")
    check(config.get("provider", {}).get("type") == "aws", f"{name}: the example is for provider.type aws")
    for type_name, node in types.items():
        if type_name == config.get("head_node_type"):
            continue
        check(node.get("min_workers") == node.get("max_workers"),
              f"{name}: {type_name}: min_workers != max_workers (placement is decided at start)")
    check(any("--head" in c for c in config.get("head_start_ray_commands", [])), f"{name}: no `ray start --head`")
    check(any("$RAY_HEAD_IP" in c for c in config.get("worker_start_ray_commands", [])),
          f"{name}: workers do not join $RAY_HEAD_IP")
    workers = sum(n.get("max_workers", 0) for t, n in types.items() if t != config.get("head_node_type"))
    check(config.get("max_workers", 0) >= workers, f"{name}: max_workers < the node types' max_workers")


# ---- KubeRay ----------------------------------------------------------------------------------------

def container_gpus(container: dict) -> int:
    limits = container.get("resources", {}).get("limits", {})
    requests = container.get("resources", {}).get("requests", {})
    if "nvidia.com/gpu" in requests:
        check(requests["nvidia.com/gpu"] == limits.get("nvidia.com/gpu"),
              f"{container.get('name')}: nvidia.com/gpu requests != limits")
    return int(limits.get("nvidia.com/gpu", 0))


def check_pod_template(where: str, template: dict, component: str | None, images: set[str]) -> list[dict]:
    spec = template.get("spec", {})
    containers = spec.get("containers", [])
    if not check(bool(containers), f"{where}: no containers"):
        return []
    first = containers[0]
    check(bool(first.get("name")) and bool(first.get("image")),
          f"{where}: the first container needs a name and an image")
    images.add(first.get("image", ""))
    if component:
        labels = template.get("metadata", {}).get("labels", {})
        check(labels.get("app.kubernetes.io/part-of") == "gacqd"
              and labels.get("app.kubernetes.io/component") == component,
              f"{where}: Pod labels do not match the NetworkPolicy (part-of=gacqd, component={component})")
    for env in first.get("env", []):
        check("value" in env and isinstance(env["value"], str) or "valueFrom" in env,
              f"{where}: env {env.get('name')}: value must be a string (or valueFrom)")
    volumes = {v["name"]: v for v in spec.get("volumes", [])}
    for mount in first.get("volumeMounts", []):
        check(mount["name"] in volumes, f"{where}: volumeMount {mount['name']} has no volume")
    for volume in volumes.values():
        if "persistentVolumeClaim" in volume:
            check(volume["persistentVolumeClaim"].get("claimName") == "gacqd-data",
                  f"{where}: the PVC is not gacqd-data (kuberay-common.yaml)")
    return containers


def check_ray_cluster_spec(where: str, spec: dict, images: set[str], ray_version: str) -> int:
    """The RayClusterSpec's checks; returns the GPUs the cluster declares."""
    check(spec.get("rayVersion") == ray_version,
          f"{where}: rayVersion {spec.get('rayVersion')!r} != installed Ray {ray_version}")
    auth = spec.get("authOptions", {})
    check(auth.get("mode") == "token" and auth.get("secretName") == "gacqd-ray-token",
          f"{where}: authOptions should be token mode with secretName gacqd-ray-token")
    head = spec.get("headGroupSpec")
    if not check(isinstance(head, dict), f"{where}: no headGroupSpec"):
        return 0
    params = head.get("rayStartParams", {})
    check(isinstance(params, dict) and all(isinstance(v, str) for v in params.values()),
          f"{where}: headGroupSpec.rayStartParams must map strings to strings")
    check(params.get("dashboard-host") == "0.0.0.0", f"{where}: the RayJob submitter needs dashboard-host 0.0.0.0")
    head_containers = check_pod_template(f"{where}.headGroupSpec", head.get("template", {}), "ray", images)
    gpus = container_gpus(head_containers[0]) if head_containers else 0
    mounts = {m["mountPath"] for m in head_containers[0].get("volumeMounts", [])} if head_containers else set()
    check({"/data", "/cache", "/dev/shm"} <= mounts, f"{where}: the head should mount /data, /cache and /dev/shm")
    groups = spec.get("workerGroupSpecs")
    if not check(isinstance(groups, list) and groups, f"{where}: no workerGroupSpecs"):
        return gpus
    for i, group in enumerate(groups):
        w = f"{where}.workerGroupSpecs[{i}]"
        check(bool(group.get("groupName")), f"{w}: no groupName")
        replicas, low, high = group.get("replicas"), group.get("minReplicas"), group.get("maxReplicas")
        check(all(isinstance(x, int) for x in (replicas, low, high)),
              f"{w}: replicas/minReplicas/maxReplicas must be integers")
        check(replicas == low == high, f"{w}: replicas == minReplicas == maxReplicas (placement is decided at start)")
        wparams = group.get("rayStartParams", {})
        check(isinstance(wparams, dict) and all(isinstance(v, str) for v in wparams.values()),
              f"{w}: rayStartParams must map strings to strings")
        containers = check_pod_template(w, group.get("template", {}), "ray", images)
        if containers:
            per = container_gpus(containers[0])
            check(per > 0, f"{w}: no nvidia.com/gpu limit")
            gpus += per * (replicas or 0)
    return gpus


def check_kuberay() -> None:
    import ray

    images: set[str] = set()
    common = {(d["kind"], d["metadata"]["name"]): d for d in load("kuberay-common.yaml")}
    pvc = common.get(("PersistentVolumeClaim", "gacqd-data"))
    if check(pvc is not None, "kuberay-common.yaml: no PersistentVolumeClaim gacqd-data"):
        check("ReadWriteMany" in pvc["spec"].get("accessModes", []),
              "kuberay-common.yaml: the PVC should be ReadWriteMany")
        check("storage" in pvc["spec"].get("resources", {}).get("requests", {}),
              "kuberay-common.yaml: the PVC has no size")
    policy = common.get(("NetworkPolicy", "gacqd-ray"))
    if check(policy is not None, "kuberay-common.yaml: no NetworkPolicy gacqd-ray"):
        check(policy["spec"]["podSelector"]["matchLabels"] == {"app.kubernetes.io/part-of": "gacqd",
                                                              "app.kubernetes.io/component": "ray"},
              "kuberay-common.yaml: gacqd-ray selects other Pods than the Ray nodes")
        ports = [p.get("port") for rule in policy["spec"]["ingress"] for p in rule.get("ports", [])]
        check(8265 in ports, "kuberay-common.yaml: the operator's access to the dashboard (8265) is missing")

    (cluster,) = load("kuberay-raycluster.yaml")
    check(cluster.get("apiVersion") == "ray.io/v1" and cluster.get("kind") == "RayCluster",
          "kuberay-raycluster.yaml: not apiVersion ray.io/v1, kind RayCluster")
    check(bool(cluster.get("metadata", {}).get("name")), "kuberay-raycluster.yaml: no metadata.name")
    cluster_gpus = check_ray_cluster_spec("kuberay-raycluster.yaml spec", cluster.get("spec", {}), images,
                                          ray.__version__)
    head = cluster["spec"]["headGroupSpec"]["template"]["spec"]["containers"][0]
    with open(os.path.join(DEPLOY, "kuberay-raycluster.yaml")) as f:
        comment_gpus = re.search(r"wait_for_cluster\.py --gpus (\d+)", f.read())
    check(comment_gpus is not None and int(comment_gpus.group(1)) == cluster_gpus,
          f"kuberay-raycluster.yaml: the example command's --gpus differs from the cluster's {cluster_gpus} GPUs")
    check(head.get("name") == "ray-head",
          "kuberay-raycluster.yaml: the example `kubectl exec -c ray-head` needs the container ray-head")

    (job,) = load("kuberay-rayjob.yaml")
    check(job.get("apiVersion") == "ray.io/v1" and job.get("kind") == "RayJob",
          "kuberay-rayjob.yaml: not apiVersion ray.io/v1, kind RayJob")
    spec = job.get("spec", {})
    entrypoint = spec.get("entrypoint")
    if check(isinstance(entrypoint, str) and "gacqd run" in entrypoint,
             "kuberay-rayjob.yaml: no `gacqd run` entrypoint"):
        check("--address auto" in entrypoint,
              "kuberay-rayjob.yaml: the entrypoint should join the cluster with --address auto")
        check(not re.search(r"&&|\|\||;|\$\(|`", entrypoint),
              "kuberay-rayjob.yaml: the entrypoint has shell syntax; KubeRay's submitter shell would take it")
    check(spec.get("submissionMode", "K8sJobMode") == "K8sJobMode",
          "kuberay-rayjob.yaml: submissionMode should be K8sJobMode")
    check(isinstance(spec.get("shutdownAfterJobFinishes"), bool),
          "kuberay-rayjob.yaml: shutdownAfterJobFinishes must be a boolean")
    job_gpus = check_ray_cluster_spec("kuberay-rayjob.yaml spec.rayClusterSpec", spec.get("rayClusterSpec", {}), images,
                                      ray.__version__)
    submitter = spec.get("submitterPodTemplate")
    if check(isinstance(submitter, dict), "kuberay-rayjob.yaml: no submitterPodTemplate"):
        check(submitter.get("spec", {}).get("restartPolicy") == "Never",
              "kuberay-rayjob.yaml: the submitter's restartPolicy must be Never")
        containers = check_pod_template("kuberay-rayjob.yaml submitterPodTemplate", submitter, "ray-submitter", images)
        check(bool(containers) and "command" not in containers[0],
              "kuberay-rayjob.yaml: leave the submitter's command to KubeRay")
    text = open(os.path.join(DEPLOY, "kuberay-rayjob.yaml")).read()
    commented = re.findall(r"#\s+python /opt/gacqd/deploy/wait_for_cluster\.py[^\n]*", text)
    for line in [entrypoint or ""] + commented:
        gpus, _ = gpus_in(line)
        check(gpus == job_gpus, f"kuberay-rayjob.yaml: an entrypoint waits for {gpus} GPUs, the cluster has {job_gpus}")
    for block in [entrypoint or ""] + [re.sub(r"\n\s*#\s*", " ", m) for m in
                                        re.findall(r"#   python /opt.*?(?=\n  [a-z])", text, re.S)]:
        _, workers = gpus_in(block)
        check(workers == job_gpus - 1, f"kuberay-rayjob.yaml: evaluation.num_workers={workers}, want {job_gpus - 1}")
    check("--expand-env" in text and "'$GACQD_ARCHIVE_TOKEN'" in text,
          "kuberay-rayjob.yaml: the remote-archive variant should pass the token as '$GACQD_ARCHIVE_TOKEN' with "
          "--expand-env")

    archive = {(d["kind"], d["metadata"]["name"]): d for d in load("kuberay-archive.yaml")}
    deployment = archive.get(("Deployment", "gacqd-archive"))
    service = archive.get(("Service", "gacqd-archive"))
    if check(deployment is not None and service is not None,
             "kuberay-archive.yaml: no Deployment and Service gacqd-archive"):
        dspec = deployment["spec"]
        pod_labels = dspec["template"]["metadata"]["labels"]
        check(dspec["selector"]["matchLabels"].items() <= pod_labels.items(),
              "kuberay-archive.yaml: selector does not match the Pods")
        check(service["spec"]["selector"].items() <= pod_labels.items(),
              "kuberay-archive.yaml: Service selector does not match the Pods")
        check(dspec.get("replicas") == 1 and dspec.get("strategy", {}).get("type") == "Recreate",
              "kuberay-archive.yaml: one replica with the Recreate strategy (one journal writer)")
        containers = check_pod_template("kuberay-archive.yaml Deployment", dspec["template"], "archive", set())
        if containers:
            args = containers[0].get("args", [])
            check(all(isinstance(a, str) for a in args), "kuberay-archive.yaml: args must be strings")
            check(args[:2] == ["archive", "serve"], "kuberay-archive.yaml: args should start with `archive serve`")
            check("--token" in args and "--host" in args, "kuberay-archive.yaml: serve with --host and --token")
            port = args[args.index("--port") + 1] if "--port" in args else None
            check(port == "50051" and service["spec"]["ports"][0]["port"] == 50051,
                  "kuberay-archive.yaml: ports disagree")
    check(len(images) == 1, f"the Ray Pods use different images: {sorted(images)}")
    check(cluster_gpus == job_gpus, f"the RayCluster declares {cluster_gpus} GPUs, the RayJob's cluster {job_gpus}")


def check_ray_cluster_commands() -> None:
    text = open(os.path.join(DEPLOY, "ray-cluster.yaml")).read()
    (config,) = load("ray-cluster.yaml")
    workers = sum(n.get("max_workers", 0) for t,
                  n in config["available_node_types"].items() if t != config["head_node_type"])
    gpus, num_workers = gpus_in(re.sub(r"\n#\s*", " ", text.split("cluster_name:")[0]))
    total = workers + 1  # the example instance type has one GPU per node
    check(gpus == total and num_workers == total - 1,
          f"ray-cluster.yaml: the example waits for {gpus} GPUs with {num_workers} workers; the cluster has {total}")


def main() -> int:
    check_ray_cluster()
    check_ray_cluster_commands()
    check_kuberay()
    if problems:
        print("\n".join(f"problem: {p}" for p in problems))
        return 1
    names = sorted(n for n in os.listdir(DEPLOY) if n.endswith(".yaml"))
    print(f"ok: {', '.join(names)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
