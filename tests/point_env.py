"""PointReach: a task that learns in seconds on a CPU, for the learner's learning tests.

A point in [-2, 2]^2 starts uniformly in [-1, 1]^2; the action is its velocity in [-1, 1]^2 (x 0.1 per
step) and the reward is minus its distance to the origin. Returns over 20 steps: about -16 for a random
policy, about -5 for one that heads straight home.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Out(NamedTuple):
    obs: jax.Array
    reward: jax.Array
    terminated: jax.Array


class PointReach:
    obs_size = 2
    action_size = 2

    def reset(self, key):
        return jax.random.uniform(key, (2,), minval=-1.0, maxval=1.0)

    def observe(self, position):
        return position

    def step(self, position, action):
        position = jnp.clip(position + 0.1 * action, -2.0, 2.0)
        return position, Out(position, -jnp.linalg.norm(position), jnp.zeros((), bool))
