"""The loop a run runs, chosen once from its config: `sync` (the paper's order), `tick` (the device-resident
streaming tick, in this process), `async` (streaming evaluator processes beside a training learner process),
or the single-policy baselines'. Each loop class says which services it needs (`in_process`: none but the
archive, no Ray; `streaming`: a streaming evaluator pool; `trainer`: a single-policy trainer instead of the GAC
learner) and has `describe(config)`, `compile()` and `run()`."""

from __future__ import annotations

from services.run.async_loop import AsyncLoop
from services.run.config import RunConfig
from services.run.single_policy_loop import SinglePolicyLoop
from services.run.sync_loop import SyncLoop
from services.run.tick_loop import TickLoop

Loop = SyncLoop | TickLoop | AsyncLoop | SinglePolicyLoop


def loop_class(config: RunConfig) -> type[Loop]:
    """The loop of `config` (its `mode` and `pipeline`)."""
    if config.mode == "single-policy":
        return SinglePolicyLoop
    return {"sync": SyncLoop, "tick": TickLoop, "async": AsyncLoop}[config.pipeline]
