"""Single-policy Deep RL training (the paper's baselines TD3, SAC, DroQ): one actor, updates every env step.

N parallel environments step with the exploring actor; each step's N transitions go to the replay
buffer, then one critic update (and an actor update every `policy_delay` steps) runs. Episodes reset
on termination or after `episode_length` steps. Any environment with the tasks' functional interface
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
    num_envs: int = 16
    episode_length: int = 1000
    warmup_steps: int = 100  # env steps (per env) of uniform random actions before learning
    exploration_noise: float = 0.1  # TD3: Gaussian noise on the deterministic action
    policy_delay: int = 2  # actor update every this many critic updates (TD3: 2; SAC/DroQ use 1)


class TrainerState(NamedTuple):
    learner: LearnerState
    env: Any  # [N] environment states
    t: jax.Array  # [N] steps into the episode
    returns: jax.Array  # [N] return of the current episode so far
    step: jax.Array  # [] env steps taken per env


class SinglePolicyTrainer:
    """Jitted `init(key)` and `run(state, num_steps) -> (state, mean return of episodes ended)`."""

    def __init__(self, env, learner: Learner, config: SinglePolicyConfig = SinglePolicyConfig()):
        self.env, self.learner, self.config = env, learner, config
        self.run = jax.jit(self._run, static_argnames="num_steps", donate_argnums=0)
        self.evaluate = jax.jit(self._evaluate, static_argnames="num_episodes")

    def init(self, key: jax.Array) -> TrainerState:
        k_learner, k_env = jax.random.split(key)
        env = jax.vmap(self.env.reset)(jax.random.split(k_env, self.config.num_envs))
        n = self.config.num_envs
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

    def _run(self, state: TrainerState, num_steps: int) -> tuple[TrainerState, jax.Array]:
        c, learner = self.config, self.learner
        delay = 1 if learner.policy.spec.head == "gaussian" else c.policy_delay

        def env_step(state: TrainerState, key):
            k_act, k_reset, k_critic, k_actor = jax.random.split(key, 4)
            ls = state.learner
            obs = jax.vmap(self.env.observe)(state.env)
            action = self._explore(ls.ac, obs, k_act, state.step)
            env, out = jax.vmap(self.env.step)(state.env, action)
            replay = learner.replay.add(ls.replay, Batch(obs, action, out.reward, out.obs,
                                                         out.terminated.astype(jnp.float32)),
                                        jnp.ones(c.num_envs, bool))
            ac = ls.ac
            learning = state.step >= c.warmup_steps
            ac = jax.lax.cond(learning, lambda a: learner._critic_step(replay)(a, k_critic)[0], lambda a: a, ac)
            ac = jax.lax.cond(learning & (state.step % delay == 0),
                              lambda a: learner._actor_step(replay)(a, k_actor)[0], lambda a: a, ac)
            t = state.t + 1
            returns = state.returns + out.reward
            done = out.terminated | (t >= c.episode_length)
            fresh = jax.vmap(self.env.reset)(jax.random.split(k_reset, c.num_envs))
            pick = lambda new, old: jnp.where(done.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
            env = jax.tree.map(pick, fresh, env)
            finished = jnp.where(done, returns, jnp.nan)
            new = TrainerState(ls._replace(ac=ac, replay=replay), env, jnp.where(done, 0, t),
                               jnp.where(done, 0.0, returns), state.step + 1)
            return new, finished

        key, k_steps = jax.random.split(state.learner.key)
        state = state._replace(learner=state.learner._replace(key=key))
        state, finished = jax.lax.scan(env_step, state, jax.random.split(k_steps, num_steps))
        return state, jnp.nanmean(finished)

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
                                      length=self.config.episode_length)
            return jnp.sum(rewards)

        return jnp.mean(jax.vmap(episode)(jax.random.split(key, num_episodes)))
