"""Single-policy Deep RL training (the paper's baselines TD3, SAC, DroQ): one actor, updates every env step.

N parallel environments step with the exploring actor; each step's N transitions go to the replay
buffer, then `critic_updates_per_step` critic updates (and an actor update every `policy_delay` steps)
run. Episodes reset on termination or after `episode_length` steps. Any environment with the tasks' functional interface
(`reset(key)`, `observe(state)`, `step(state, action) -> (state, out)` with `out.obs`, `out.reward`,
`out.terminated`) works, MJX tasks included.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from learner.gac import Learner, LearnerState
from learner.replay import Batch
from learner.sac import sample_action


@dataclasses.dataclass(frozen=True)
class SinglePolicyConfig:
    warmup_steps: int = 100  # env steps (per env) of uniform random actions before learning
    exploration_noise: float = 0.1  # TD3: Gaussian noise on the deterministic action
    policy_delay: int = 2  # actor update every this many env steps (TD3: 2; SAC/DroQ use 1)
    critic_updates_per_step: int = 1  # critic updates per env step (DroQ: a high update-to-data ratio)

    def __post_init__(self) -> None:
        for name in ("warmup_steps", "policy_delay", "critic_updates_per_step"):
            if getattr(self, name) < (0 if name == "warmup_steps" else 1):
                raise ValueError(f"{name} must be >= {0 if name == 'warmup_steps' else 1}, got {getattr(self, name)}")


class TrainerState(NamedTuple):
    learner: LearnerState
    env: Any  # [N] environment states
    t: jax.Array  # [N] steps into the episode
    returns: jax.Array  # [N] return of the current episode so far
    step: jax.Array  # [] env steps taken per env


class SinglePolicyTrainer:
    """Jitted `init(key)` and `run(state, num_steps) -> (state, mean return of episodes ended)`."""

    def __init__(self, env, learner: Learner, config: SinglePolicyConfig = SinglePolicyConfig(), num_envs: int = 16,
                 episode_length: int = 1000):
        self.env, self.learner, self.config = env, learner, config
        self.num_envs, self.episode_length = num_envs, episode_length
        self.init = jax.jit(self._init)
        self.run = jax.jit(self._run, static_argnames="num_steps", donate_argnums=0)
        self.evaluate = jax.jit(self._evaluate, static_argnames="num_episodes")

    def _init(self, key: jax.Array) -> TrainerState:
        k_learner, k_env = jax.random.split(key)
        env = jax.vmap(self.env.reset)(jax.random.split(k_env, self.num_envs))
        n = self.num_envs
        return TrainerState(self.learner.init(k_learner), env, jnp.zeros(n, jnp.int32), jnp.zeros(n),
                            jnp.zeros((), jnp.int32))

    def _explore(self, ac, obs, key, step):
        policy, c = self.learner.policy, self.config
        k_noise, k_random = jax.random.split(key)
        if policy.spec.head == "gaussian":
            action = sample_action(policy, ac.actor, obs, k_noise)[0]
        else:
            noise = c.exploration_noise * jax.random.normal(k_noise, (obs.shape[0], policy.action_size))
            action = jnp.clip(policy.act(ac.actor, obs) + noise, -1.0, 1.0)
        random = jax.random.uniform(k_random, action.shape, minval=-1.0, maxval=1.0)
        return jnp.where(step < c.warmup_steps, random, action)

    def _run(self, state: TrainerState, num_steps: int) -> tuple[TrainerState, dict]:
        """`num_steps` env steps of every environment with their updates. Metrics: the mean return of the
        episodes that ended, and the mean losses (and SAC's alpha) of the updates made (NaN if none)."""
        c, learner = self.config, self.learner

        def critic_updates(ac, replay, key):
            ac, metrics = jax.lax.scan(learner._critic_step(replay), ac, jax.random.split(key, c.critic_updates_per_step))
            return ac, jax.tree.map(jnp.mean, metrics)

        def actor_update(ac, replay, key):
            return learner._actor_step(replay)(ac, key)

        def skipped(update):
            def keep(ac, replay, key):
                shapes = jax.eval_shape(update, ac, replay, key)[1]
                return ac, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)
            return keep

        def env_step(state: TrainerState, key):
            k_act, k_reset, k_critic, k_actor = jax.random.split(key, 4)
            ls = state.learner
            obs = jax.vmap(self.env.observe)(state.env)
            action = self._explore(ls.ac, obs, k_act, state.step)
            env, out = jax.vmap(self.env.step)(state.env, action)
            replay = learner.replay.add(ls.replay, Batch(obs, action, out.reward, out.obs,
                                                         out.terminated.astype(jnp.float32)),
                                        jnp.ones(self.num_envs, bool))
            learning = state.step >= c.warmup_steps
            ac, critic_metrics = jax.lax.cond(learning, critic_updates, skipped(critic_updates), ls.ac, replay, k_critic)
            ac, actor_metrics = jax.lax.cond(learning & (state.step % c.policy_delay == 0), actor_update,
                                             skipped(actor_update), ac, replay, k_actor)
            t = state.t + 1
            returns = state.returns + out.reward
            done = out.terminated | (t >= self.episode_length)
            fresh = jax.vmap(self.env.reset)(jax.random.split(k_reset, self.num_envs))
            pick = lambda new, old: jnp.where(done.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
            env = jax.tree.map(pick, fresh, env)
            finished = jnp.where(done, returns, jnp.nan)
            new = TrainerState(ls._replace(ac=ac, replay=replay), env, jnp.where(done, 0, t),
                               jnp.where(done, 0.0, returns), state.step + 1)
            return new, (finished, {**critic_metrics, **actor_metrics})

        key, k_steps = jax.random.split(state.learner.key)
        state = state._replace(learner=state.learner._replace(key=key))
        state, (finished, metrics) = jax.lax.scan(env_step, state, jax.random.split(k_steps, num_steps))
        return state, {"mean_return": jnp.nanmean(finished), **jax.tree.map(jnp.nanmean, metrics)}

    def _evaluate(self, state: TrainerState, key: jax.Array, num_episodes: int = 8) -> jax.Array:
        """Mean return of the greedy actor over `num_episodes` episodes (masked after termination)."""
        policy, actor = self.learner.policy, state.learner.ac.actor

        def episode(key):
            env = self.env.reset(key)

            def step(carry, _):
                env, obs, alive = carry
                env, out = self.env.step(env, policy.act(actor, obs))
                return (env, out.obs, alive & ~out.terminated), jnp.where(alive, out.reward, 0.0)

            _, rewards = jax.lax.scan(step, (env, self.env.observe(env), jnp.ones((), bool)), None,
                                      length=self.episode_length)
            return jnp.sum(rewards)

        return jnp.mean(jax.vmap(episode)(jax.random.split(key, num_episodes)))
