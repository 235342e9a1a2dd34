"""The single-policy Deep RL baselines' loop (the paper's Algorithm "Single-Policy Deep RL Training").

Each generation the trainer (a Ray actor, `services.run.single_policy_service`) trains one actor for T steps of
B parallel environments; the greedy actor is then evaluated once on the pool (not counted as evaluations of
the budget's B) and inserted, so the archive shows what a single policy covers.
"""

from __future__ import annotations

import numpy as np
import ray

from services.run import metrics as M
from services.run.offspring import insert_offspring
from services.run.state import RunState
from services.run.sync_loop import Phases, SyncLoop


class SinglePolicyLoop(SyncLoop):
    """Generations of a single-policy trainer, its greedy actor evaluated on the pool."""


    def __init__(self, state: RunState, pool, trainer):
        self.state, self.pool, self.trainer = state, pool, trainer

    @staticmethod
    def describe(config) -> str:
        t = config.task
        return (f"the trainer ({config.batch_size} {t.name} environments x {t.episode_length} steps with their "
                "updates) and the greedy actor's rollout")

    def compile(self) -> dict[str, float]:
        trainer = self.trainer.compile.remote()
        return {"rollout": max(self.pool.warmup(1)), "trainer": ray.get(trainer)}

    def close(self) -> None:
        """Nothing to close: its generations are not journaled (a resumed trainer restarts its episodes)."""

    def step(self) -> dict:
        state, g, phases = self.state, self.state.generation, Phases()
        trained = ray.get(self.trainer.train.remote())
        actor = ray.get(self.trainer.actor.remote())[None]
        phases.lap("train")
        result = self.pool.evaluate(actor, state.keys(g).evaluation)  # the greedy actor, measured
        phases.lap("evaluate")
        columns, archive = insert_offspring(state, g, {"actor": actor}, {"actor": np.full((1, 2), -1, np.int64)},
                                            result.evaluation, result.keys, result.slots)
        phases.lap("insert")
        columns.update(M.learner_columns(trained))
        columns.update({M.TRAIN_RETURN: trained["mean_return"], M.ENV_STEPS: trained["env_steps"]})
        state.add_transitions(trained["env_steps"])
        return state.close_generation(columns, phases.total, {**phases.seconds, "checkpoint": 0.0},
                                      busy_phase="train", archive=archive)
