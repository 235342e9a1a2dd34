"""What evaluating a batch of policies takes and gives, light to import (JAX and NumPy, no MuJoCo): the
settings that fix a compiled rollout (`EvaluatorConfig`), its results (`Evaluation`,
`Transitions`), the per-policy keys and the checks of an evaluator's inputs. A run's driver needs these and
never the physics: the MJX rollout (`evaluators.rollout`) loads in the evaluator processes only.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evaluators.task_specs import TASKS, SolverSettings, TaskSpec
from learner.config import PolicySpec, genotype_size
from learner.networks import PolicyNetwork


class Evaluation(NamedTuple):
    """Fitness (sum of rewards up to termination) and descriptor (feet-contact fractions) per policy."""

    fitness: np.ndarray  # [B] float32
    descriptors: np.ndarray  # [B, D] float32 in [0, 1]
    episode_lengths: np.ndarray  # [B] int32: the steps taken (T, or fewer after a fall)


class Transitions(NamedTuple):
    """A batch of episodes, batch-major and compact: `obs[:, t + 1]` is the next observation of step t.

    Steps after a termination are padding: `valid` is False there and their entries are zero.
    """

    obs: np.ndarray  # [B, T + 1, O] float32
    actions: np.ndarray  # [B, T, A] float32, in [-1, 1]
    rewards: np.ndarray  # [B, T] float32
    terminations: np.ndarray  # [B, T] bool: the robot fell at this step
    truncations: np.ndarray  # [B, T] bool: the episode was cut at T while alive
    valid: np.ndarray  # [B, T] bool: the step happened (no termination before it)
    qpos: np.ndarray | None = None  # [B, T + 1, nq] with `record_qpos`: the start, then after each step

    @staticmethod
    def shapes(batch_size: int, episode_length: int, obs_size: int, action_size: int) -> Transitions:
        """The `jax.ShapeDtypeStruct`s of a rollout's transitions (no `qpos`): what a learner compiles its
        `add_episodes` for ahead of the first batch."""
        b, t, s = batch_size, episode_length, jax.ShapeDtypeStruct
        return Transitions(obs=s((b, t + 1, obs_size), jnp.float32), actions=s((b, t, action_size), jnp.float32),
                           rewards=s((b, t), jnp.float32), terminations=s((b, t), jnp.bool_),
                           truncations=s((b, t), jnp.bool_), valid=s((b, t), jnp.bool_))


@dataclasses.dataclass(frozen=True)
class EvaluatorConfig:
    """Everything that fixes a compiled rollout but the batch size."""

    task: str
    episode_length: int = 1000
    policy: PolicySpec = PolicySpec()
    stochastic: bool = False
    solver: SolverSettings = SolverSettings()
    # The key every episode's start state is drawn from (the paper's one start state per run); None: each
    # episode's own key draws its start (a fresh random start per evaluation).
    start_key: tuple[int, int] | None = None
    record_qpos: bool = False  # the rollout also returns the joint positions (for rendering)
    # Physics sub-steps per compiled loop iteration (speed vs compile time; the same results). None: all of
    # an env step's on a GPU (ant_uni B=128 on an H100: 1.64 s vs 1.79 s), one on a CPU (half the compile).
    substep_unroll: int | None = None

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {list(TASKS)}, got {self.task!r}")
        if int(self.episode_length) < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")
        if self.start_key is not None:
            object.__setattr__(self, "start_key", tuple(int(k) for k in check_start_key(self.start_key)))

    @property
    def task_spec(self) -> TaskSpec:
        return TASKS[self.task]

    @property
    def genotype_size(self) -> int:
        """The length of a flat genotype of this task's policy."""
        spec = self.task_spec
        return genotype_size(self.policy, spec.obs_size, spec.action_size)

    def check_genotypes(self, genotypes) -> None:
        """Raise ValueError unless `genotypes` is a [B, genotype_size] float32 array with B >= 1."""
        check_genotypes(genotypes, self.genotype_size, self.task, self.policy)

    def policy_network(self) -> PolicyNetwork:
        """The task's policy network (its sizes from the task table: no model is loaded)."""
        spec = self.task_spec
        return PolicyNetwork(self.policy, spec.obs_size, spec.action_size)


def check_genotypes(genotypes, expected: int, task: str, policy: PolicySpec) -> None:
    """Raise ValueError unless `genotypes` is a [B, expected] float32 array with B >= 1 (the genotype length of
    `policy` on `task`, named in the message)."""
    dtype = getattr(genotypes, "dtype", None)
    shape = tuple(getattr(genotypes, "shape", ()))
    if dtype != np.float32:
        raise ValueError(f"genotypes must be float32 of shape [B, {expected}], got dtype {dtype}")
    if len(shape) != 2 or shape[1] != expected or shape[0] < 1:
        raise ValueError(
            f"genotypes must have shape [B, {expected}] (genotype length {expected} for task "
            f"{task} and policy {list(policy.hidden_sizes)}), got {list(shape)}")


def check_start_key(start_key) -> np.ndarray:
    """`start_key` as a raw [2] uint32 key, or a ValueError naming what it is instead."""
    key = np.asarray(start_key)
    if key.shape != (2,) or not np.issubdtype(key.dtype, np.integer) or key.min() < 0 or key.max() >= 2**32:
        raise ValueError(f"start_key must be 2 unsigned 32-bit integers (a raw PRNGKey), got {start_key!r}")
    return key.astype(np.uint32)


def policy_keys(key: jax.Array, n: int) -> np.ndarray:
    """The [n, 2] uint32 per-policy keys of a batch (the pool splits these, so results match)."""
    return np.asarray(jax.random.split(key, n), dtype=np.uint32)
