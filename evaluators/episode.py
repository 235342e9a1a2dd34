"""One episode of a policy on a task, defined once: how it starts, how it steps, and what it is given.

The rollout (`evaluators.rollout`: B episodes in one scan, run by the evaluator workers and inside the
one-program generation, `evaluators.generation`) and elite playback run these same functions, so an episode is
the same whichever runs it, up to XLA's rounding.

    start:  the start state from the run's start key (every episode of a run from one state, the paper's
            setting) or from the episode's own key; the action key from the episode's key
    step:   the action on the current observation (sampled for a stochastic Gaussian head, with the
            action key folded with the step index), the feet contacts of the state the action is taken in
            (the descriptor averages them), then `Task.step`
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import numpy as np

from evaluators.evaluation import check_genotypes
from evaluators.tasks import StepOutput, Task
from learner.networks import PolicyNetwork


class Step(NamedTuple):
    data: Any  # mjx.Data after the step
    action: jax.Array  # [A] in [-1, 1]
    out: StepOutput
    contact: jax.Array  # [F] bool: the feet contacts of the state the action was taken in


def episode_keys(key: jax.Array, start_key: jax.Array | None) -> tuple[jax.Array, jax.Array]:
    """An episode's (reset key, action key) from its own key: the start state is drawn from `start_key` when
    one is given, else from the first half of its own key."""
    reset_key, action_key = jax.random.split(key)
    return (reset_key if start_key is None else start_key), action_key


@dataclasses.dataclass(frozen=True, eq=False)
class Episode:
    """A task, a policy network, an episode length T and how actions are taken."""

    task: Task
    policy: PolicyNetwork
    length: int
    stochastic: bool = False  # sample Gaussian-head actions (SAC policies); else the mean action
    substep_unroll: int = 1  # physics sub-steps per loop iteration (speed only)

    def __post_init__(self) -> None:
        if self.length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.length}")
        policy, task = self.policy, self.task
        if (policy.obs_size, policy.action_size) != (task.obs_size, task.action_size):
            raise ValueError(
                f"policy sizes (obs {policy.obs_size}, action {policy.action_size}) do not match task "
                f"{task.name} (obs {task.obs_size}, action {task.action_size})")

    @property
    def identity(self) -> str:
        """Everything that fixes this episode's programs (`learner.runtime.programs.cached_jit`)."""
        return (f"{self.task.identity} policy {self.policy.spec!r} length {self.length} stochastic {self.stochastic} "
                f"substep_unroll {self.substep_unroll}")

    def start(self, key: jax.Array, start_key: jax.Array | None) -> tuple[Any, jax.Array, jax.Array]:
        """(start state, its observation, the action key) of the episode of `key`."""
        reset_key, action_key = episode_keys(key, start_key)
        data = self.task.reset(reset_key)
        return data, self.task.observe(data), action_key

    def start_state(self, start_key: jax.Array) -> tuple[Any, jax.Array]:
        """(state, observation) every episode of a run with one start state (`start_key`) starts from."""
        data = self.task.reset(start_key)
        return data, self.task.observe(data)

    def step(self, params, data, obs: jax.Array, action_key: jax.Array, t: jax.Array) -> Step:
        """Step `t` of the episode: the policy's action on `obs`, then the task's step."""
        act_key = jax.random.fold_in(action_key, t) if self.stochastic else None
        action = self.policy.act(params, obs, act_key)
        contact = self.task.feet_contact(data)
        data, out = self.task.step(data, action, self.substep_unroll)
        return Step(data, action, out, contact)

    # ---- what an evaluator is given, checked at its edge --------------------------------------

    def check_genotypes(self, genotypes) -> None:
        """Raise ValueError unless `genotypes` is a [B, genotype_size] float32 array with B >= 1."""
        check_genotypes(genotypes, self.policy.genotype_size, self.task.name, self.policy.spec)

    @staticmethod
    def check_keys(keys, n: int) -> None:
        """Raise ValueError unless `keys` is a [n, 2] uint32 array (one raw PRNG key per episode)."""
        if tuple(np.shape(keys)) != (n, 2) or getattr(keys, "dtype", None) != np.uint32:
            raise ValueError(f"keys must be uint32 of shape [{n}, 2], got {getattr(keys, 'dtype', type(keys))} "
                             f"{list(np.shape(keys))}")
