"""The data organizer: an on-device FIFO replay buffer of transitions, with uniform sampling.

Pure functions over a `ReplayState` PyTree (Optax-style `init` / `add` / `sample`), so the buffer lives
on the accelerator and `add` donates it (no copy of the whole buffer per generation). A checkpoint saves the
rows added since the one before (`newest_rows`), and `ring_from_rows` rebuilds the exact buffer from them: the
ring's position and size are those of the count of rows ever appended.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from learner.runtime import transfers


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


def newest_rows(state: ReplayState, count: int, skip: jax.Array | int = 0) -> Batch:
    """The `count` rows written before the newest `skip`, oldest first (`count` static, at most the capacity): what
    a checkpoint saves of the buffer, the rows added since the one before (the host keeps the last n of them)."""
    capacity = state.data.rewards.shape[0]
    idx = (state.position - skip - count + jnp.arange(count)) % capacity
    return jax.tree.map(lambda x: x[idx], state.data)


def rows_bucket(rows: int, capacity: int) -> int:
    """How many of the newest rows `newest_rows` reads to hold `rows` of them: the next power of two, at most the
    capacity (so a few programs serve every count)."""
    return min(capacity, 1 << max(rows - 1, 0).bit_length())


def ring_from_rows(segments: list[tuple[int, Batch]], total: int, capacity: int) -> ReplayState:
    """The buffer (host arrays) after `total` rows were appended to a `FIFOReplay` of `capacity`, from `segments`:
    (index of its first row in the stream of appends, its rows), together holding at least the stream's last
    min(total, capacity) rows; later segments win. Position and size follow from `total`, as the ring's do."""
    first_rows = segments[0][1]
    data = Batch(*[np.zeros((capacity, *np.shape(x)[1:]), np.float32) for x in first_rows])
    low = max(total - capacity, 0)
    for first, rows in segments:
        n = len(rows.rewards)
        keep = np.arange(max(first, low), min(first + n, total))
        for buffer, x in zip(data, rows):
            buffer[keep % capacity] = np.asarray(x)[keep - first]
    return ReplayState(data, np.int32(total % capacity), np.int32(min(total, capacity)))


_newest_rows = jax.jit(newest_rows, static_argnums=1)


def saved_rows(learner_state, rows: int, transitions_added: int) -> dict:
    """What a checkpoint saves of a learner state (a NamedTuple with a `replay`) whose replay took
    `transitions_added` rows: {"state": host arrays but the replay, "transitions_added", "replay_rows": a `Batch`
    of host arrays, its newest `rows` (at most the capacity)}. The buffer's few reads are `rows_bucket` sized."""
    replay = learner_state.replay
    capacity = replay.data.rewards.shape[0]
    rows = min(rows, capacity)
    newest = transfers.to_host(_newest_rows(replay, rows_bucket(rows, capacity))) if rows else None
    return {"state": transfers.to_host(learner_state._replace(replay=None)), "transitions_added": transitions_added,
            "replay_rows": None if newest is None else Batch(*(x[len(x) - rows:] for x in newest))}
