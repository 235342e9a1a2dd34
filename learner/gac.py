"""The Generalized Actor-Critic learner: replay + an actor-critic + the framework's knobs, as pure jitted calls.

    train():  G loops of (G_critic critic steps, then G_actor actor steps)   -- one jitted call
    vary():   G_PG policy-gradient steps on every parent at once (vmapped), a fresh Adam per offspring, one
              transition batch per step shared by all offspring
    actor():  the greedy actor as a genotype (actor injection)
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from learner.algorithm import ActorCritic
from learner.config import ActorCriticConfig, LearnerConfig
from learner.crossq import make_crossq
from learner.replay import Batch, FIFOReplay, ReplayState, batch_from_transitions
from learner.runtime.programs import cached_jit
from learner.sac import make_sac
from learner.td3 import make_td3

# The actor-critic modules' code by name (their configs' side is `learner.config.ALGORITHMS`; docs/extending.md).
MODULES: dict[str, Callable[[ActorCriticConfig, int, int], ActorCritic]] = {
    "td3": make_td3,
    "sac": make_sac,
    "droq": make_sac,  # SAC with dropout and layer-normalised critics
    "crossq": make_crossq,
}


def make_actor_critic(config: ActorCriticConfig, obs_size: int, action_size: int) -> ActorCritic:
    """The actor-critic named by `config.algorithm` for these sizes."""
    return MODULES[config.algorithm](config, obs_size, action_size)


class LearnerState(NamedTuple):
    ac: Any  # the actor-critic's state
    replay: ReplayState
    key: jax.Array


class Learner:
    """Jitted learner functions for one actor-critic and one observation/action size."""

    def __init__(self, config: LearnerConfig, obs_size: int, action_size: int):
        self.config = config
        self.algorithm: ActorCritic = make_actor_critic(config.actor_critic, obs_size, action_size)
        self.policy = self.algorithm.policy
        self.replay = FIFOReplay(config.replay_capacity)
        # each call one program, its trace kept on disk (`cached_jit`: a learner process of a config traced before
        # loads it); train() and vary() one per value of their static step counts
        self.identity = f"learner {config!r} obs {obs_size} actions {action_size}"  # what fixes its programs
        self.init = cached_jit(self.initial_state, f"{self.identity} init")
        self.add = cached_jit(self.add_transitions, f"{self.identity} add", donate_argnums=(0,))
        self.add_episodes = cached_jit(self.add_episode_transitions, f"{self.identity} add_episodes",
                                       donate_argnums=(0,))
        self._compiled: dict[tuple, Any] = {}

    def train(self, state: LearnerState, num_loops: jax.Array | int | None = None, critic_steps: int | None = None,
              actor_steps: int | None = None) -> tuple[LearnerState, dict]:
        """`update` compiled (the state donated); a `num_loops` given is a run-time value."""
        return self._program("train", critic_steps=critic_steps, actor_steps=actor_steps)(state, num_loops)

    def vary(self, state: LearnerState, parents: jax.Array, key: jax.Array, pg_steps: int | None = None) -> jax.Array:
        """`pg_offspring` compiled: offspring genotypes [P, G] of the parents [P, G]."""
        return self._program("vary", pg_steps=pg_steps)(state, parents, key)

    def compile(self, state: LearnerState, *num_parents: int, episodes: Sequence = ()) -> None:
        """Compile train() and vary() of each number of parents, and `add_episodes` of each batch of
        `episodes` (`jax.ShapeDtypeStruct`s of a rollout's transitions), without running them (or load them
        from the caches)."""
        self._program("train", critic_steps=None, actor_steps=None).lower(state, None).compile()
        for transitions in episodes:
            self.add_episodes.lower(state, transitions).compile()
        for n in sorted(set(num_parents) - {0}):
            parents = jax.ShapeDtypeStruct((n, self.policy.genotype_size), jnp.float32)
            self._program("vary", pg_steps=None).lower(state, parents, jax.ShapeDtypeStruct((2,), jnp.uint32)).compile()

    def _program(self, name: str, **static):
        """The compiled `train` (state donated) or `vary` for these values of its static arguments."""
        key = (name, *static.items())
        if key not in self._compiled:
            fn, donate = (self.update, (0,)) if name == "train" else (self.pg_offspring, ())
            self._compiled[key] = cached_jit(functools.partial(fn, **static), f"{self.identity} {name} {static}",
                                             donate_argnums=donate)
        return self._compiled[key]

    def initial_state(self, key: jax.Array) -> LearnerState:
        """The pure function that `init` compiles (the single-policy trainer calls it inside its own program)."""
        k_ac, k_state = jax.random.split(key)
        replay = self.replay.init(self.policy.obs_size, self.policy.action_size)
        return LearnerState(self.algorithm.init(k_ac), replay, k_state)

    def add_transitions(self, state: LearnerState, batch: Batch, valid: jax.Array) -> LearnerState:
        """The rows of `batch` where `valid` into the replay (the pure function `add` compiles)."""
        return state._replace(replay=self.replay.add(state.replay, batch, valid))

    def add_episode_transitions(self, state: LearnerState, transitions) -> LearnerState:
        """A fixed rollout's batch-major episodes ([B, T] steps) into the replay, their valid steps' rows
        (`replay.batch_from_transitions`): the pure function `add_episodes` compiles, one program."""
        return self.add_transitions(state, *batch_from_transitions(transitions))

    def _sample(self, replay: ReplayState, key: jax.Array) -> Batch:
        return self.replay.sample(replay, key, self.config.minibatch_size)

    def update(self, state: LearnerState, num_loops: jax.Array | int | None = None, critic_steps: int | None = None,
               actor_steps: int | None = None) -> tuple[LearnerState, dict]:
        """G loops of G_critic critic steps then G_actor actor steps; returns the mean losses. The pure
        function that `train` jits (the single-policy trainer calls it inside its own jitted step).

        A `num_loops` (G) passed as an array is a run-time value: one compilation serves every G.
        """
        c = self.config
        num_loops = c.num_loops if num_loops is None else num_loops
        critic_steps = c.critic_steps if critic_steps is None else critic_steps
        actor_steps = c.actor_steps if actor_steps is None else actor_steps
        def loop(ac, key):  # a loop's batches in one gather (H100, TD3 ant: +5% over sampling per step)
            k_rows, k_critic, k_actor = jax.random.split(key, 3)
            batches = self.replay.sample(state.replay, k_rows, c.minibatch_size, num_batches=critic_steps + actor_steps)
            critic_batches = jax.tree.map(lambda x: x[:critic_steps], batches)
            actor_batches = jax.tree.map(lambda x: x[critic_steps:], batches)
            ac, critic_metrics = jax.lax.scan(lambda ac, xs: self.algorithm.update_critic(ac, *xs), ac,
                                              (critic_batches, jax.random.split(k_critic, critic_steps)),
                                              unroll=c.unroll)
            ac, actor_metrics = jax.lax.scan(lambda ac, xs: self.algorithm.update_actor(ac, *xs), ac,
                                             (actor_batches, jax.random.split(k_actor, actor_steps)))
            steps = {**(critic_metrics if critic_steps else {}), **(actor_metrics if actor_steps else {})}
            return ac, {k: jnp.mean(v) for k, v in steps.items()}  # the losses of the steps that ran

        key, k_loops = jax.random.split(state.key)

        def body(i, carry):
            ac, totals = carry
            ac, metrics = loop(ac, jax.random.fold_in(k_loops, i))
            return ac, jax.tree.map(jnp.add, totals, metrics)

        shapes = jax.eval_shape(loop, state.ac, k_loops)[1]
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        ac, totals = jax.lax.fori_loop(0, num_loops, body, (state.ac, zeros))
        metrics = jax.tree.map(lambda t: t / jnp.maximum(num_loops, 1), totals)
        return state._replace(ac=ac, key=key), metrics

    def pg_offspring(self, state: LearnerState, parents: jax.Array, key: jax.Array,
                     pg_steps: int | None = None) -> jax.Array:
        """The PG emitter (the pure function `vary` compiles): offspring genotypes [P, G], `pg_steps` Adam steps
        (lr pg_lr) on the actor loss from each parent.

        Each step draws one batch of transitions that every offspring's step uses (as QDax's PGA-ME), and a key of
        its own for each offspring's loss (a stochastic one, SAC's, draws its own actions)."""
        steps = self.config.pg_steps if pg_steps is None else pg_steps
        tx = optax.adam(self.config.pg_lr)
        grad = jax.vmap(jax.grad(self.algorithm.pg_loss), in_axes=(0, None, None, 0))
        num_parents = parents.shape[0]

        def step(carry, k):
            params, opt_state = carry  # [P, ...] each
            k_batch, k_loss = jax.random.split(k)
            grads = grad(params, state.ac, self._sample(state.replay, k_batch), jax.random.split(k_loss, num_parents))
            updates, opt_state = jax.vmap(tx.update)(grads, opt_state)
            return (optax.apply_updates(params, updates), opt_state), None

        params = jax.vmap(self.policy.unravel)(parents)
        (params, _), _ = jax.lax.scan(step, (params, jax.vmap(tx.init)(params)), jax.random.split(key, steps))
        return jax.vmap(lambda p: ravel_pytree(p)[0])(params)

    def actor_genotype(self, state: LearnerState) -> jax.Array:
        """The greedy actor as a flat genotype (actor injection)."""
        return ravel_pytree(state.ac.actor)[0]
