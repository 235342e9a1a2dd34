"""Single-policy Deep RL training (the paper's baselines TD3, SAC, DroQ): one actor, updated every env step.

N parallel environments step with the exploring actor; each step's N transitions go to the replay
buffer, then the learner trains at a fixed update-to-data ratio *per transition*: N x
`critic_updates_per_transition` critic updates, one actor update after every `policy_delay` of them.
That is one GAC `train()` of G = N x ratio / policy_delay loops of (G_critic = policy_delay, G_actor = 1):

    TD3   ratio 1,  policy_delay 2    (N/2 loops of 2 critic + 1 actor update)
    SAC   ratio 1,  policy_delay 1    (N loops of 1 + 1)
    DroQ  ratio 20, policy_delay 20   (N loops of 20 + 1: DroQ's 20 critic updates per transition)

Episodes reset on termination or after `episode_length` steps. Any environment with the tasks' functional
interface (`reset(key)`, `observe(state)`, `step(state, action) -> (state, out)` with `out.obs`,
`out.reward`, `out.terminated`) works, MJX tasks included.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from learner.config import SinglePolicyConfig
from learner.gac import Learner, LearnerState
from learner.replay import Batch
from learner.sac import sample_action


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
        self.loops_per_step = config.loops_per_env_step(num_envs)
        self.init = jax.jit(self._init)
        self.run = jax.jit(self._run, static_argnames="num_steps", donate_argnums=0)
        self.evaluate = jax.jit(self._evaluate, static_argnames="num_episodes")

    def _init(self, key: jax.Array) -> TrainerState:
        k_learner, k_env = jax.random.split(key)
        env = jax.vmap(self.env.reset)(jax.random.split(k_env, self.num_envs))
        n = self.num_envs
        return TrainerState(self.learner.initial_state(k_learner), env, jnp.zeros(n, jnp.int32), jnp.zeros(n),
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

        def train(ls: LearnerState) -> tuple[LearnerState, dict]:
            return learner.update(ls, self.loops_per_step, critic_steps=c.policy_delay, actor_steps=1)

        def skip(ls: LearnerState) -> tuple[LearnerState, dict]:
            shapes = jax.eval_shape(train, ls)[1]
            return ls, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)

        def env_step(state: TrainerState, key):
            k_act, k_reset = jax.random.split(key)
            ls = state.learner
            obs = jax.vmap(self.env.observe)(state.env)
            action = self._explore(ls.ac, obs, k_act, state.step)
            env, out = jax.vmap(self.env.step)(state.env, action)
            ls = ls._replace(replay=learner.replay.add(ls.replay, Batch(obs, action, out.reward, out.obs,
                                                                        out.terminated.astype(jnp.float32)),
                                                       jnp.ones(self.num_envs, bool)))
            ls, metrics = jax.lax.cond(state.step >= c.warmup_steps, train, skip, ls)
            t = state.t + 1
            returns = state.returns + out.reward
            done = out.terminated | (t >= self.episode_length)
            fresh = jax.vmap(self.env.reset)(jax.random.split(k_reset, self.num_envs))
            pick = lambda new, old: jnp.where(done.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)  # noqa: E731
            env = jax.tree.map(pick, fresh, env)
            finished = jnp.where(done, returns, jnp.nan)
            new = TrainerState(ls, env, jnp.where(done, 0, t), jnp.where(done, 0.0, returns), state.step + 1)
            return new, (finished, metrics)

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
