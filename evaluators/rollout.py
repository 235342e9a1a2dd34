"""The batched rollout: B policies (flat genotypes) for T steps in one jitted, vmapped `lax.scan`."""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evaluators.tasks import TASKS, SolverSettings, Task, make_task
from learner.networks import PolicyNetwork, PolicySpec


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


RolloutFn = Callable[[jax.Array, jax.Array, jax.Array | None], tuple[Evaluation, Transitions]]


def episode_keys(key: jax.Array, start_key: jax.Array | None) -> tuple[jax.Array, jax.Array]:
    """An episode's (reset key, action key) from its own key: the start state is drawn from `start_key` when
    one is given (every episode of a run from the same state, the paper's setting), else from its own key."""
    reset_key, action_key = jax.random.split(key)
    return (reset_key if start_key is None else start_key), action_key


def make_rollout(task: Task, policy: PolicyNetwork, episode_length: int, stochastic: bool = False,
                 substep_unroll: int = 1) -> RolloutFn:
    """Jitted `rollout(genotypes [B, G] float32, keys [B, 2] uint32, start_key [2] uint32 | None) ->
    (Evaluation, Transitions)`.

    Each policy's episode depends only on its genotype, its key and the start key, up to XLA's rounding in its
    slot of the compiled batch: the same keys in the same slot of a batch of the same size give the same bits.
    With a `start_key` every episode starts from the state it draws (see `episode_keys`); the per-episode key
    still draws the actions of stochastic policies. `stochastic` samples Gaussian-head actions (SAC
    policies); otherwise actions are the policy's mean. `substep_unroll` physics steps run per loop
    iteration (speed only).

    The descriptor is the mean feet contact of the states the episode's actions were taken in (s_0 ... s_L-1,
    as QDax's `state_desc`), the fitness the sum of the rewards of its steps (the one it fell at included).
    """
    if episode_length < 1:
        raise ValueError(f"episode_length must be >= 1, got {episode_length}")

    def episode(genotype: jax.Array, key: jax.Array, start_key: jax.Array | None):
        params = policy.unravel(genotype)
        reset_key, action_key = episode_keys(key, start_key)
        data = task.reset(reset_key)
        obs0 = task.observe(data)

        def env_step(carry, t):
            data, obs, alive = carry
            act_key = jax.random.fold_in(action_key, t) if stochastic else None
            action = policy.act(params, obs, act_key)
            contact = task.feet_contact(data)  # of the state the action is taken in
            data, out = task.step(data, action, substep_unroll)
            valid = alive
            record = (jnp.where(valid, action, 0.0), jnp.where(valid, out.obs, 0.0),
                      jnp.where(valid, out.reward, 0.0), out.terminated & valid, valid, contact & valid)
            return (data, out.obs, alive & ~out.terminated), record

        (_, _, alive_at_end), (actions, next_obs, rewards, terminations, valid, contacts) = jax.lax.scan(
            env_step, (data, obs0, jnp.ones((), bool)), jnp.arange(episode_length))
        steps = jnp.maximum(jnp.sum(valid), 1)
        evaluation = Evaluation(
            fitness=jnp.sum(rewards),
            descriptors=jnp.sum(contacts, axis=0, dtype=jnp.float32) / steps,
            episode_lengths=jnp.sum(valid, dtype=jnp.int32),
        )
        truncations = jnp.zeros((episode_length,), bool).at[-1].set(alive_at_end)
        transitions = Transitions(
            obs=jnp.concatenate([obs0[None], next_obs]), actions=actions, rewards=rewards,
            terminations=terminations, truncations=truncations, valid=valid,
        )
        return evaluation, transitions

    return jax.jit(jax.vmap(episode, in_axes=(0, 0, None)))


class BatchEvaluator:
    """A task, a policy network, an episode length and a start, with the rollout compiled once per batch shape.

    Calls are validated at this edge: genotypes must be a [B, genotype_size] float32 array. `start_key` (a raw
    [2] uint32 key): every episode starts from the state it draws; None: each from its own key's.
    """

    def __init__(self, task: Task, policy: PolicyNetwork, episode_length: int, stochastic: bool = False,
                 substep_unroll: int = 1, start_key: tuple[int, int] | None = None):
        if (policy.obs_size, policy.action_size) != (task.obs_size, task.action_size):
            raise ValueError(
                f"policy sizes (obs {policy.obs_size}, action {policy.action_size}) do not match task "
                f"{task.name} (obs {task.obs_size}, action {task.action_size})")
        self.task = task
        self.policy = policy
        self.episode_length = int(episode_length)
        self.substep_unroll = substep_unroll
        self.start_key = None if start_key is None else check_start_key(start_key)
        self._rollout = make_rollout(task, policy, self.episode_length, stochastic, substep_unroll)

    @property
    def genotype_size(self) -> int:
        return self.policy.genotype_size

    def check_genotypes(self, genotypes) -> None:
        """Raise ValueError unless `genotypes` is a [B, genotype_size] float32 array with B >= 1."""
        expected = self.genotype_size
        dtype = getattr(genotypes, "dtype", None)
        shape = tuple(getattr(genotypes, "shape", ()))
        if dtype != np.float32:
            raise ValueError(f"genotypes must be float32 of shape [B, {expected}], got dtype {dtype}")
        if len(shape) != 2 or shape[1] != expected or shape[0] < 1:
            raise ValueError(
                f"genotypes must have shape [B, {expected}] (genotype length {expected} for task "
                f"{self.task.name} and policy {list(self.policy.spec.hidden_sizes)}), got {list(shape)}")

    def __call__(self, genotypes, keys) -> tuple[Evaluation, Transitions]:
        """Evaluate on the device; returns device arrays (no host transfer)."""
        self.check_genotypes(genotypes)
        keys = jnp.asarray(keys)
        if keys.shape != (genotypes.shape[0], 2) or keys.dtype != jnp.uint32:
            raise ValueError(f"keys must be uint32 of shape [{genotypes.shape[0]}, 2], got "
                             f"{keys.dtype} {list(keys.shape)}")
        start_key = None if self.start_key is None else jnp.asarray(self.start_key)
        return self._rollout(jnp.asarray(genotypes), keys, start_key)

    def evaluate(self, genotypes, key: jax.Array) -> tuple[Evaluation, Transitions]:
        """Evaluate with per-policy keys split from one key; returns host (numpy) arrays."""
        return jax.device_get(self(genotypes, policy_keys(key, len(genotypes))))


def check_start_key(start_key) -> np.ndarray:
    """`start_key` as a raw [2] uint32 key, or a ValueError naming what it is instead."""
    key = np.asarray(start_key)
    if key.shape != (2,) or not np.issubdtype(key.dtype, np.integer) or key.min() < 0 or key.max() >= 2**32:
        raise ValueError(f"start_key must be 2 unsigned 32-bit integers (a raw PRNGKey), got {start_key!r}")
    return key.astype(np.uint32)


def policy_keys(key: jax.Array, n: int) -> np.ndarray:
    """The [n, 2] uint32 per-policy keys of a batch (the pool splits these, so results match)."""
    return np.asarray(jax.random.split(key, n), dtype=np.uint32)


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


def build_evaluator(config: EvaluatorConfig) -> BatchEvaluator:
    """The task's batch evaluator for `config` (loads the model; compiles lazily per batch shape)."""
    task = make_task(config.task, config.solver)
    policy = PolicyNetwork(config.policy, task.obs_size, task.action_size)
    unroll = config.substep_unroll or (task.spec.frame_skip if jax.default_backend() == "gpu" else 1)
    return BatchEvaluator(task, policy, config.episode_length, config.stochastic, unroll, config.start_key)
