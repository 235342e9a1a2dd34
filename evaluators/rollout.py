"""The batched rollout: B policies (flat genotypes) for T steps in one jitted, vmapped `lax.scan`."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from evaluators.episode import Episode, episode_keys
from evaluators.evaluation import Evaluation, EvaluatorConfig, Transitions, check_start_key, policy_keys
from evaluators.tasks import Task, make_task
from learner.networks import PolicyNetwork
from learner.runtime import transfers
from learner.runtime.programs import cached_jit

RolloutFn = Callable[[jax.Array, jax.Array, jax.Array | None], tuple[Evaluation, Transitions]]


def make_rollout(episode: Episode, record_qpos: bool = False) -> RolloutFn:
    """`rollout_function` jitted (its trace cached on disk: `learner.runtime.programs.cached_jit`)."""
    return cached_jit(rollout_function(episode, record_qpos),
                      f"rollout of {episode.identity} record_qpos {record_qpos}")


def rollout_function(episode: Episode, record_qpos: bool = False, fixed_start: bool = False) -> RolloutFn:
    """The pure `rollout(genotypes [B, G] float32, keys [B, 2] uint32, start_key [2] uint32 | None) ->
    (Evaluation, Transitions)`: B `episode`s in one vmapped `lax.scan` over its T steps. With `fixed_start` its
    third argument is the run's one start state instead (`Episode.start_state`, made once: an MJX reset is a
    program of its own, with conditionals in its solver that a vmapped step does not keep).

    Each policy's episode depends only on its genotype, its key and the start key, up to XLA's rounding in its
    slot of the compiled batch: the same keys in the same slot of a batch of the same size give the same bits.
    With a `start_key` every episode starts from the state it draws (`episode_keys`); the per-episode key
    still draws the actions of stochastic policies. The descriptor is the mean feet contact of the states the
    episode's actions were taken in (s_0 ... s_L-1, as QDax's `state_desc`), the fitness the sum of the
    rewards of its steps (the one it fell at included). `record_qpos` also records the joint positions.
    """

    def one(genotype: jax.Array, key: jax.Array, start):
        params = episode.policy.unravel(genotype)
        if fixed_start:
            (data, obs0), action_key = start, episode_keys(key, None)[1]
        else:
            data, obs0, action_key = episode.start(key, start)

        def env_step(carry, t):
            data, obs, alive = carry
            step = episode.step(params, data, obs, action_key, t)
            out, valid = step.out, alive
            record = (jnp.where(valid, step.action, 0.0), jnp.where(valid, out.obs, 0.0),
                      jnp.where(valid, out.reward, 0.0), out.terminated & valid, valid, step.contact & valid,
                      jnp.where(valid, step.data.qpos, 0.0) if record_qpos else None)
            return (step.data, out.obs, alive & ~out.terminated), record

        (_, _, alive_at_end), (actions, next_obs, rewards, terminations, valid, contacts, qpos) = jax.lax.scan(
            env_step, (data, obs0, jnp.ones((), bool)), jnp.arange(episode.length))
        steps = jnp.maximum(jnp.sum(valid), 1)
        evaluation = Evaluation(
            fitness=jnp.sum(rewards),
            descriptors=jnp.sum(contacts, axis=0, dtype=jnp.float32) / steps,
            episode_lengths=jnp.sum(valid, dtype=jnp.int32),
        )
        truncations = jnp.zeros((episode.length,), bool).at[-1].set(alive_at_end)
        transitions = Transitions(
            obs=jnp.concatenate([obs0[None], next_obs]), actions=actions, rewards=rewards,
            terminations=terminations, truncations=truncations, valid=valid,
            qpos=jnp.concatenate([data.qpos[None], qpos]) if record_qpos else None,
        )
        return evaluation, transitions

    return jax.vmap(one, in_axes=(0, 0, None))


class BatchEvaluator:
    """An episode definition and a start, with the rollout compiled once per batch shape.

    Calls are validated at this edge: genotypes must be a [B, genotype_size] float32 array, keys [B, 2]
    uint32. `start_key` (a raw [2] uint32 key): every episode starts from the state it draws; None: each
    from its own key's.
    """

    def __init__(self, episode: Episode, start_key: tuple[int, int] | None = None, record_qpos: bool = False):
        self.episode = episode
        self.start_key = None if start_key is None else check_start_key(start_key)
        self._rollout = make_rollout(episode, record_qpos)

    @property
    def task(self) -> Task:
        return self.episode.task

    @property
    def policy(self) -> PolicyNetwork:
        return self.episode.policy

    @property
    def episode_length(self) -> int:
        return self.episode.length

    @property
    def genotype_size(self) -> int:
        return self.policy.genotype_size

    def check_genotypes(self, genotypes) -> None:
        self.episode.check_genotypes(genotypes)

    def __call__(self, genotypes, keys) -> tuple[Evaluation, Transitions]:
        """Evaluate on the device; returns device arrays (no host transfer)."""
        self.episode.check_genotypes(genotypes)
        self.episode.check_keys(keys, genotypes.shape[0])
        start_key = None if self.start_key is None else jnp.asarray(self.start_key)
        if isinstance(genotypes, np.ndarray):
            genotypes, keys = transfers.to_device((genotypes, np.asarray(keys)))
        return self._rollout(jnp.asarray(genotypes), jnp.asarray(keys), start_key)

    def evaluate(self, genotypes, key: jax.Array) -> tuple[Evaluation, Transitions]:
        """Evaluate with per-policy keys split from one key; returns host (numpy) arrays."""
        return jax.device_get(self(genotypes, policy_keys(key, len(genotypes))))


def build_episode(config: EvaluatorConfig) -> Episode:
    """The episode definition of `config` (loads the model once per process)."""
    task = make_task(config.task, config.solver)
    unroll = config.substep_unroll or (task.spec.frame_skip if jax.default_backend() == "gpu" else 1)
    return Episode(task, config.policy_network(), int(config.episode_length), config.stochastic, unroll)


def build_evaluator(config: EvaluatorConfig) -> BatchEvaluator:
    """The task's batch evaluator for `config` (loads the model; compiles lazily per batch shape)."""
    return BatchEvaluator(build_episode(config), config.start_key, config.record_qpos)
