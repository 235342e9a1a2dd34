"""The learner service: a Ray actor holding the GAC learner's state and replay buffer on its device.

Each method is one jitted call. `add_episodes` and `add_rows` take the evaluators' transitions as Ray object
references, so they go from the object store to the learner's device without passing through the driver.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from learner.gac import Learner, LearnerConfig, LearnerState
from learner.replay import saved_rows
from learner.runtime import actors, faults, transfers


class LearnerService:
    """`add_episodes(transitions)`, `train()`, `vary(parents, key)`, `actor()`, `state()` /
    `restore(state)`, and `compile(num_parents)` ahead of the first generation."""

    def __init__(self, config: LearnerConfig, obs_size: int, action_size: int, seed: int = 0):
        self.learner = Learner(config, obs_size, action_size)
        self._state: LearnerState = self.learner.init(jax.random.PRNGKey(seed))
        self.transitions_added = 0
        self.train_calls = 0  # in this process (`learner.runtime.faults`)

    def add_episodes(self, transitions: list[Any]) -> int:
        """Add the fixed rollout's `Transitions` ([B, T] steps of whole episodes), objects or Ray object
        references; returns the valid rows added."""
        return self._add(transitions, self.learner.add_episodes)

    def _add(self, parts: list[Any], add) -> int:
        import ray

        added = 0
        for part in (ray.get(p) if isinstance(p, ray.ObjectRef) else p for p in parts):
            transfers.count(transfers.FROM_PROCESS, part)
            self._state = add(self._state, transfers.to_device(part))
            added += int(np.sum(part.valid))
        self.transitions_added += added
        return added

    def train(self, num_loops: int | None = None) -> dict[str, float]:
        """G loops of critic and actor steps; the mean losses, the replay size and the seconds taken."""
        self.train_calls += 1
        faults.point("train", self.train_calls)
        start = time.perf_counter()
        self._state, metrics = self.learner.train(self._state, num_loops)
        metrics = {k: float(v) for k, v in transfers.to_host(metrics).items()}
        metrics["replay_size"] = int(self._state.replay.size)
        c = self.learner.config
        metrics["critic_steps"] = (c.num_loops if num_loops is None else num_loops) * c.critic_steps
        metrics["train_seconds"] = time.perf_counter() - start
        return metrics

    def compile(self, *num_parents: int, episodes: Sequence = ()) -> float:
        """Compile `train()` and `vary()` of each number of parents and `add_episodes` of each batch of
        `episodes` (shapes of a rollout's transitions) without running them (or load them from the
        persistent cache), so the first generation starts at full speed; returns the seconds taken."""
        start = time.perf_counter()
        self.learner.compile(self._state, *num_parents, episodes=episodes)
        return time.perf_counter() - start

    def vary(self, parents: np.ndarray, key: np.ndarray) -> np.ndarray:
        """PG offspring of a [P, genotype_size] float32 batch of parents."""
        expected = self.learner.policy.genotype_size
        if parents.dtype != np.float32 or parents.ndim != 2 or parents.shape[1] != expected:
            raise ValueError(f"parents must be float32 of shape [P, {expected}], got {parents.dtype} "
                             f"{list(parents.shape)}")
        transfers.count(transfers.FROM_PROCESS, parents)
        return transfers.to_host(self.learner.vary(self._state, transfers.to_device(parents), key))

    def actor(self) -> np.ndarray:
        """The greedy actor's genotype."""
        return transfers.to_host(self.learner.actor_genotype(self._state))

    def transfers(self) -> dict[str, int]:
        """This process's bytes moved (`learner.runtime.transfers`)."""
        return transfers.counts()

    def where(self) -> tuple[int, str]:
        """(process id, Ray node id) of this learner."""
        import os

        import ray

        return os.getpid(), ray.get_runtime_context().get_node_id()

    def device(self) -> str:
        """The JAX device this learner computes on (`transfers.device_name`)."""
        return transfers.device_name()

    def gpu_ids(self) -> list[int]:
        """The GPUs Ray gave this actor (its CUDA_VISIBLE_DEVICES)."""
        import ray

        return [int(i) for i in ray.get_gpu_ids()]

    def state(self, replay_rows: int = 0) -> dict:
        """Host copy of the networks, optimizer states and RNG, the transitions added, and the replay's newest
        `replay_rows` rows (`learner.replay.saved_rows`): what a checkpoint saves."""
        return saved_rows(self._state, replay_rows, self.transitions_added)

    def restore(self, saved: dict) -> None:
        """Load a `state()` whose `state` holds the whole replay (or None: the current one is kept)."""
        state = saved["state"]
        if state.replay is None:
            state = state._replace(replay=self._state.replay)
        self._state = transfers.to_device(state)
        self.transitions_added = saved["transitions_added"]


def start_learner(config: LearnerConfig, obs_size: int, action_size: int, seed: int = 0,
                  num_gpus: float | None = None):
    """The learner as a Ray actor, on a GPU when the cluster has one (`num_gpus=None`)."""
    import ray

    if num_gpus is None:
        num_gpus = 1.0 if ray.cluster_resources().get("GPU", 0) >= 1 else 0.0
    # Restarted by Ray if its process or node is lost (fresh, until the run restores a checkpoint); the calls
    # in flight then fail, so the run knows.
    actor = ray.remote(LearnerService).options(**actors.actor_options(num_gpus, num_cpus=1, max_restarts=3,
                                                                      max_task_retries=0))
    return actor.remote(config, obs_size, action_size, seed)
