"""The loop a run runs, chosen once from its config: `sync` (the paper's order), `async` (streaming evaluators
beside a training learner), or the single-policy baselines'. Each loop class says which services it needs
(`streaming`: a streaming evaluator pool; `trainer`: a single-policy trainer instead of the GAC learner) and
has `describe(config)`, `compile()` and `run()`."""

from __future__ import annotations

from services.run.async_loop import AsyncLoop
from services.run.config import RunConfig
from services.run.single_policy_loop import SinglePolicyLoop
from services.run.sync_loop import SyncLoop

Loop = SyncLoop | AsyncLoop | SinglePolicyLoop


def loop_class(config: RunConfig) -> type[Loop]:
    """The loop of `config` (its `mode` and `pipeline`)."""
    if config.mode == "single-policy":
        return SinglePolicyLoop
    return AsyncLoop if config.pipeline == "async" else SyncLoop
