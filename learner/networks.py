"""Policy networks, defined once: the learner trains them and the evaluators unravel genotypes into them.

A genotype is the flat float32 vector of a policy's parameters (`jax.flatten_util.ravel_pytree` order).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from learner.config import ACTIVATION_NAMES, PolicySpec

ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "tanh": jnp.tanh,
    "relu": jax.nn.relu,
    "elu": jax.nn.elu,
}
assert tuple(ACTIVATIONS) == ACTIVATION_NAMES
LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


class PolicyMLP(nn.Module):
    """MLP torso; a tanh deterministic head, or a Gaussian head returning (mean, log_std)."""

    hidden_sizes: tuple[int, ...]
    action_size: int
    activation: str = "relu"
    gaussian: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array | tuple[jax.Array, jax.Array]:
        act = ACTIVATIONS[self.activation]
        h = obs
        for size in self.hidden_sizes:
            h = act(nn.Dense(size)(h))
        if not self.gaussian:
            return jnp.tanh(nn.Dense(self.action_size)(h))
        mean = nn.Dense(self.action_size)(h)
        log_std = jnp.clip(nn.Dense(self.action_size)(h), LOG_STD_MIN, LOG_STD_MAX)
        return mean, log_std


@dataclasses.dataclass(frozen=True)
class PolicyNetwork:
    """A policy of a fixed observation/action size, with its genotype <-> parameters mapping."""

    spec: PolicySpec
    obs_size: int
    action_size: int

    @property
    def module(self) -> PolicyMLP:
        return PolicyMLP(self.spec.hidden_sizes, self.action_size, self.spec.activation,
                         gaussian=self.spec.head == "gaussian")

    def init(self, key: jax.Array):
        """Random parameters (Flax's default initializers)."""
        return self.module.init(key, jnp.zeros((self.obs_size,), jnp.float32))

    @functools.cached_property
    def _param_shapes(self):
        return jax.eval_shape(self.init, jax.random.key(0))

    @property
    def genotype_size(self) -> int:
        return int(sum(np.prod(leaf.shape) for leaf in jax.tree.leaves(self._param_shapes)))

    @functools.cached_property
    def _unravel(self) -> Callable:
        zeros = jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), self._param_shapes)
        with jax.ensure_compile_time_eval():
            return ravel_pytree(zeros)[1]

    def unravel(self, genotype: jax.Array):
        """Flat float32 genotype -> parameter PyTree."""
        return self._unravel(genotype)

    @functools.partial(jax.jit, static_argnums=(0, 2))
    def init_genotypes(self, key: jax.Array, n: int) -> jax.Array:
        """`n` random policies as a [n, genotype_size] float32 array (one program: eagerly, Flax's initializers
        would compile each of their operations alone)."""
        return jax.vmap(lambda k: ravel_pytree(self.init(k))[0])(jax.random.split(key, n))

    def act(self, params, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """Action in [-1, 1]^A. Gaussian heads sample when given a key and return tanh(mean) otherwise."""
        out = self.module.apply(params, obs)
        if self.spec.head == "deterministic":
            return out
        mean, log_std = out
        if key is None:
            return jnp.tanh(mean)
        return jnp.tanh(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape))


class CriticMLP(nn.Module):
    """Q(s, a): MLP on [obs, action]; DroQ puts dropout then layer normalization before each activation."""

    hidden_sizes: tuple[int, ...] = (256, 256)
    dropout_rate: float = 0.0
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, deterministic: bool = True) -> jax.Array:
        h = jnp.concatenate([obs, action], axis=-1)
        for size in self.hidden_sizes:
            h = nn.Dense(size)(h)
            if self.dropout_rate > 0:
                h = nn.Dropout(self.dropout_rate, deterministic=deterministic)(h)
            if self.layer_norm:
                h = nn.LayerNorm()(h)
            h = jax.nn.relu(h)
        return nn.Dense(1)(h)[..., 0]


class TwinCritic(nn.Module):
    """`num_critics` critics fused into one batched network (a leading critic axis on every parameter).

    Returns [num_critics, ...] Q-values; one fused network runs faster than separate ones on a GPU. The first
    critic alone is `TwinCritic(..., num_critics=1)` applied to `first_critic(params)`.
    """

    hidden_sizes: tuple[int, ...] = (256, 256)
    dropout_rate: float = 0.0
    layer_norm: bool = False
    num_critics: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, deterministic: bool = True) -> jax.Array:
        ensemble = nn.vmap(CriticMLP, variable_axes={"params": 0}, split_rngs={"params": True, "dropout": True},
                           in_axes=None, out_axes=0, axis_size=self.num_critics)
        return ensemble(self.hidden_sizes, self.dropout_rate, self.layer_norm)(obs, action, deterministic)


def first_critic(params):
    """The parameters (or variables) of critic 0 of a fused ensemble, as those of an ensemble of one critic (what
    TD3's and CrossQ's actor loss reads: Q_1 alone, without computing the others)."""
    return jax.tree.map(lambda p: p[:1], params)
