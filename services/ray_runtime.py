"""Starting or joining Ray: the embedded single-node default binds every port to 127.0.0.1."""

from __future__ import annotations

import os

LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def start_local_ray(num_cpus: int | None = None, num_gpus: int | None = None, log_to_driver: bool = True) -> None:
    """Start an embedded single-node Ray whose processes listen on loopback only, without a dashboard.

    With cluster mode off, Ray takes 127.0.0.1 as the node address, and its processes (which inherit the
    environment) bind there. Does nothing when this process already runs Ray.
    """
    os.environ[LOOPBACK_ENV] = "0"
    import ray
    from ray._private import ray_constants

    # Read once when Ray is imported; this process may have imported Ray before the variable was set.
    ray_constants.ENABLE_RAY_CLUSTER = False
    if ray.is_initialized():  # e.g. a test session's Ray, or a caller that started its own
        return
    ray.init(address="local", num_cpus=num_cpus, num_gpus=num_gpus, include_dashboard=False,
             log_to_driver=log_to_driver, configure_logging=True, logging_level="warning")


def connect_ray(address: str, log_to_driver: bool = True) -> None:
    """Join an existing Ray cluster at `address` (e.g. `ray://head:10001` or `head:6379`).

    A loopback head (`127.0.0.1:PORT`, as `deploy/local_cluster.sh` starts) is joined on loopback too.
    """
    if address.rpartition(":")[0].split("//")[-1] in ("127.0.0.1", "localhost"):
        os.environ[LOOPBACK_ENV] = "0"
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False
    import ray

    ray.init(address=address, log_to_driver=log_to_driver, logging_level="warning")
