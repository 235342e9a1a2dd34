"""The project's JAX processes as Ray actors, set up one way: the learner, the single-policy trainer and the
evaluator workers each take `actor_options`, and a pool without a stated share takes `gpus_per_worker`."""

from __future__ import annotations

from typing import Any


def actor_options(num_gpus: float, **options: Any) -> dict:
    """Ray's `.options(...)` for a JAX actor on `num_gpus` GPUs: JAX grows its GPU memory as it needs it (the
    processes sharing a GPU would otherwise each take most of it), and one given no GPU runs on the CPU."""
    env_vars = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
    if num_gpus == 0:
        env_vars["JAX_PLATFORMS"] = "cpu"
    return {"num_gpus": num_gpus, "runtime_env": {"env_vars": env_vars}, **options}


def gpus_per_worker(num_workers: int) -> float:
    """The cluster's GPUs shared by `num_workers` workers, a whole GPU each at most (0 without GPUs)."""
    import ray

    total = ray.cluster_resources().get("GPU", 0.0)
    return min(1.0, total / num_workers) if total else 0.0
