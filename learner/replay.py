"""The data organizer: an on-device FIFO replay buffer of transitions, with uniform sampling.

Pure functions over a `ReplayState` PyTree (Optax-style `init` / `add` / `sample`), so the buffer lives
on the accelerator and `add` donates it (no copy of the whole buffer per generation).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp


class Batch(NamedTuple):
    """Transitions as rows: what the actor-critic updates consume."""

    obs: jax.Array  # [N, O]
    actions: jax.Array  # [N, A]
    rewards: jax.Array  # [N]
    next_obs: jax.Array  # [N, O]
    terminations: jax.Array  # [N] float32: 1 where the episode ended by a fall (no bootstrap)


class ReplayState(NamedTuple):
    data: Batch  # [capacity, ...] each
    position: jax.Array  # [] int32: the next row to write
    size: jax.Array  # [] int32: rows filled


class DataOrganizer(Protocol):
    """What the learner needs from a replay organizer; other organizers plug in here."""

    def init(self, obs_size: int, action_size: int) -> ReplayState: ...

    def add(self, state: ReplayState, transitions: Batch, valid: jax.Array) -> ReplayState: ...

    def sample(self, state: ReplayState, key: jax.Array, batch_size: int, num_batches: int | None = None) -> Batch: ...


class FIFOReplay:
    """Fixed capacity; the oldest rows are overwritten first."""

    def __init__(self, capacity: int = 1_000_000):
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.capacity = int(capacity)

    def init(self, obs_size: int, action_size: int) -> ReplayState:
        c = self.capacity
        data = Batch(jnp.zeros((c, obs_size), jnp.float32), jnp.zeros((c, action_size), jnp.float32),
                     jnp.zeros((c,), jnp.float32), jnp.zeros((c, obs_size), jnp.float32), jnp.zeros((c,), jnp.float32))
        return ReplayState(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def add(self, state: ReplayState, transitions: Batch, valid: jax.Array) -> ReplayState:
        """Append the rows where `valid` (a fixed-size batch with padding), in order, wrapping around."""
        valid = valid.astype(bool)
        offsets = jnp.cumsum(valid) - 1
        rows = jnp.where(valid, (state.position + offsets) % self.capacity, self.capacity)  # padding: dropped
        n = jnp.sum(valid, dtype=jnp.int32)
        if transitions.rewards.shape[0] > self.capacity:  # only the newest `capacity` rows can stay
            keep = offsets >= n - self.capacity
            rows = jnp.where(keep, rows, self.capacity)
        data = jax.tree.map(lambda buf, x: buf.at[rows].set(x.astype(buf.dtype), mode="drop"), state.data, transitions)
        return ReplayState(data, (state.position + n) % self.capacity, jnp.minimum(state.size + n, self.capacity))

    def sample(self, state: ReplayState, key: jax.Array, batch_size: int, num_batches: int | None = None) -> Batch:
        """`batch_size` rows drawn uniformly (with replacement) from the filled ones; with `num_batches`,
        that many batches at once (leading axis), in one gather."""
        shape = (batch_size,) if num_batches is None else (num_batches, batch_size)
        idx = jax.random.randint(key, shape, 0, jnp.maximum(state.size, 1))
        return jax.tree.map(lambda x: x[idx], state.data)


def batch_from_transitions(transitions) -> tuple[Batch, jax.Array]:
    """Rows and validity mask from an evaluator's batch-major `Transitions` ([B, T] steps)."""
    obs = transitions.obs
    b, t = transitions.rewards.shape
    flat = lambda x: jnp.reshape(x, (b * t,) + x.shape[2:])  # noqa: E731
    batch = Batch(flat(obs[:, :-1]), flat(transitions.actions), flat(transitions.rewards), flat(obs[:, 1:]),
                  flat(transitions.terminations).astype(jnp.float32))
    return batch, flat(transitions.valid)
