"""The single-policy Deep RL baselines as a Ray actor: `learner.single_policy` on an MJX task.

One `train()` call is one generation: T steps of the B parallel environments, with the updates of
`single_policy` (critic updates at a fixed ratio per transition, an actor update every `policy_delay` of them).
"""

from __future__ import annotations

import time

import jax
import numpy as np
from jax.flatten_util import ravel_pytree

from evaluators.tasks import make_task
from learner.gac import Learner
from learner.replay import saved_rows
from learner.single_policy import SinglePolicyTrainer
from services.common.config import RunConfig


class SinglePolicyService:
    """`train()`, `actor()`, `state()` / `restore(state)`, `where()`, with the trainer's state on this actor's
    device."""

    def __init__(self, config: RunConfig):
        task = make_task(config.task.name)
        learner = Learner(config.learner, task.obs_size, task.action_size)
        self.config = config
        self.trainer = SinglePolicyTrainer(task, learner, config.single_policy, config.batch_size,
                                           config.task.episode_length)
        self._state = self.trainer.init(jax.random.PRNGKey(config.seed))
        self.transitions_added = 0

    def train(self) -> dict[str, float]:
        """T env steps of every environment with their updates: mean return of the episodes that ended."""
        start = time.perf_counter()
        steps = self.config.task.episode_length
        learning_before = int(self._state.step) >= self.config.single_policy.warmup_steps
        self._state, metrics = self.trainer.run(self._state, num_steps=steps)
        metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
        seconds = time.perf_counter() - start
        warmup = self.config.single_policy.warmup_steps
        learning_steps = steps if learning_before else max(0, int(self._state.step) - warmup)
        self.transitions_added += steps * self.config.batch_size
        return {**{k: v if np.isfinite(v) else None for k, v in metrics.items()},
                "env_steps": steps * self.config.batch_size, "train_seconds": seconds,
                "critic_steps": learning_steps * self.trainer.loops_per_step * self.config.single_policy.policy_delay,
                "replay_size": int(self._state.learner.replay.size)}

    def compile(self) -> float:
        """Compile `train()` (or load it from the persistent cache) without running it; returns the seconds."""
        start = time.perf_counter()
        self.trainer.run.lower(self._state, num_steps=self.config.task.episode_length).compile()
        return time.perf_counter() - start

    def where(self) -> tuple[int, str]:
        """(process id, Ray node id) of this trainer."""
        import os

        import ray

        return os.getpid(), ray.get_runtime_context().get_node_id()

    def actor(self) -> np.ndarray:
        """The greedy actor's genotype."""
        return np.asarray(ravel_pytree(self._state.learner.ac.actor)[0])

    def state(self, replay_rows: int = 0) -> dict:
        """What a checkpoint saves of the learner (`learner.replay.saved_rows`: the replay's newest `replay_rows`
        rows) and the step count; the environments restart their episodes on restore."""
        return {**saved_rows(self._state.learner, replay_rows, self.transitions_added), "step": int(self._state.step)}

    def restore(self, saved: dict) -> None:
        learner = saved["state"]
        if learner.replay is None:
            learner = learner._replace(replay=self._state.learner.replay)
        self._state = self._state._replace(learner=jax.device_put(learner),
                                           step=jax.numpy.asarray(saved.get("step", 0), jax.numpy.int32))
        self.transitions_added = saved["transitions_added"]
