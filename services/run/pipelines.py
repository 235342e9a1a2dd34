"""The loop a run runs, chosen once from its config: `sync` (the paper's order), `tick` (the device-resident
streaming tick, in this process), `async` (streaming evaluator processes beside a training learner process),
or the single-policy baselines'. Each pipeline says which services it needs (`in_process`: none but the
archive, no Ray; `streaming`: a streaming evaluator pool; `trainer`: a single-policy trainer instead of the GAC
learner); its loop class has `describe(config)`, `compile()` and `run()`. Light: the checks before a run read
the table without importing a loop (and JAX with it)."""

from __future__ import annotations

import dataclasses
import importlib
from typing import TYPE_CHECKING

from services.common.config import RunConfig

if TYPE_CHECKING:
    from services.run.async_loop import AsyncLoop
    from services.run.single_policy_loop import SinglePolicyLoop
    from services.run.sync_loop import SyncLoop
    from services.run.tick_loop import TickLoop

    Loop = SyncLoop | TickLoop | AsyncLoop | SinglePolicyLoop


@dataclasses.dataclass(frozen=True)
class Pipeline:
    loop: str  # "module:Class"
    streaming: bool = False
    trainer: bool = False
    in_process: bool = False


PIPELINES = {
    "sync": Pipeline("services.run.sync_loop:SyncLoop"),
    "tick": Pipeline("services.run.tick_loop:TickLoop", in_process=True),
    "async": Pipeline("services.run.async_loop:AsyncLoop", streaming=True),
    "single-policy": Pipeline("services.run.single_policy_loop:SinglePolicyLoop", trainer=True),
}


def pipeline_of(config: RunConfig) -> Pipeline:
    """The pipeline of `config` (its `mode` and `pipeline`)."""
    return PIPELINES["single-policy" if config.mode == "single-policy" else config.pipeline]


def loop_class(config: RunConfig) -> type[Loop]:
    """The loop class of `config`'s pipeline (imported here: the loops load JAX and MJX)."""
    module, name = pipeline_of(config).loop.split(":")
    return getattr(importlib.import_module(module), name)
