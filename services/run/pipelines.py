"""The loop a run runs, chosen once from its config: `device` (each generation one program on this process's one
device, no Ray), `sync` (the paper's order over Ray's evaluator and learner processes: several devices or
nodes, or local single-node Ray), or the single-policy baselines'. `auto` (the default) is `device` on a machine
of at most one GPU and `sync` with `--address` or several GPUs. Each pipeline says which services it needs
(`in_process`: none but the archive, no Ray; `trainer`: a single-policy trainer instead of the GAC learner); its
loop class has `describe(config)`, `compile()` and `run()`. Light: the checks before a run read the table
without importing a loop (and JAX with it)."""

from __future__ import annotations

import dataclasses
import glob
import importlib
import os
from typing import TYPE_CHECKING

from services.common.config import RunConfig

if TYPE_CHECKING:
    from services.run.device_loop import DeviceLoop
    from services.run.single_policy_loop import SinglePolicyLoop
    from services.run.sync_loop import SyncLoop

    Loop = SyncLoop | DeviceLoop | SinglePolicyLoop


@dataclasses.dataclass(frozen=True)
class Pipeline:
    loop: str  # "module:Class"
    trainer: bool = False
    in_process: bool = False


PIPELINES = {
    "sync": Pipeline("services.run.sync_loop:SyncLoop"),
    "device": Pipeline("services.run.device_loop:DeviceLoop", in_process=True),
    "single-policy": Pipeline("services.run.single_policy_loop:SinglePolicyLoop", trainer=True),
}


def visible_gpus() -> int:
    """The NVIDIA GPUs this process may use (the driver's list, narrowed by CUDA_VISIBLE_DEVICES), counted
    without starting JAX or CUDA."""
    present = len(glob.glob("/proc/driver/nvidia/gpus/*"))
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is None:
        return present
    return min(present, len([d for d in visible.split(",") if d.strip() and d.strip() != "-1"]))


def resolve(config: RunConfig, address: str | None = None) -> RunConfig:
    """`config` with its pipeline chosen where it says `auto`: `sync` with a Ray cluster's `address` or several
    GPUs (the Ray path spreads over them), else `device` (one process on its one device, measured the faster on
    one GPU and on a CPU: docs/running.md)."""
    if config.pipeline != "auto" or config.mode == "single-policy":
        return config
    chosen = "sync" if address or visible_gpus() > 1 else "device"
    return dataclasses.replace(config, pipeline=chosen)


def pipeline_of(config: RunConfig) -> Pipeline:
    """The pipeline of `config` (its `mode` and `pipeline`; `auto` as `resolve` would choose it here)."""
    if config.mode == "single-policy":
        return PIPELINES["single-policy"]
    return PIPELINES[resolve(config).pipeline]


def loop_class(config: RunConfig) -> type[Loop]:
    """The loop class of `config`'s pipeline (imported here: the loops load JAX and MJX)."""
    module, name = pipeline_of(config).loop.split(":")
    return getattr(importlib.import_module(module), name)
