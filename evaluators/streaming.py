"""The streaming evaluator: N episode slots on the device, advanced C steps per compiled call.

A fixed [B, T] rollout keeps a fallen policy's slot busy until step T. Here every slot holds one episode;
one jitted, vmapped call (`chunk`) first starts the episodes given to free slots, then advances every slot C
steps. An episode that ends (a fall, or step T) frees its slot when the call returns, and the next call
fills it from the queue of genotypes. The genotypes are an [N, G] input, so a new policy in a slot costs no
compilation.

Per episode, the results are the fixed-batch rollout's (`evaluators.rollout.make_rollout`): the same reset
and action keys, the same steps, rewards summed over a [T] row with zeros after the end, contacts averaged
over the steps taken; transitions come back per chunk as rows tagged with their episode and step.
"""

from __future__ import annotations

import collections
import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evaluators.episode import Episode, check_start_key
from evaluators.rollout import Evaluation


class Slots(NamedTuple):
    """The device state of N episode slots (leading axis N everywhere)."""

    data: Any  # mjx.Data
    obs: jax.Array  # [N, O] the observation the next action is taken on
    genotypes: jax.Array  # [N, G]
    action_key: jax.Array  # [N, 2] uint32
    t: jax.Array  # [N] int32 steps taken in the episode
    alive: jax.Array  # [N] bool: no termination yet
    busy: jax.Array  # [N] bool: the slot holds an episode not yet handed back
    rewards: jax.Array  # [N, T] float32, zero after the episode's end (the fixed rollout's row)
    contacts: jax.Array  # [N, T, F] bool


class ChunkRows(NamedTuple):
    """A chunk's steps, [N, C] each: the transitions of every slot, `valid` where a step of an episode ran."""

    obs: jax.Array  # [N, C, O]
    actions: jax.Array  # [N, C, A]
    rewards: jax.Array  # [N, C]
    next_obs: jax.Array  # [N, C, O]
    terminations: jax.Array  # [N, C] bool: the robot fell at this step
    truncations: jax.Array  # [N, C] bool: the episode reached T alive at this step
    valid: jax.Array  # [N, C] bool
    step: jax.Array  # [N, C] int32: the step's index in its episode


class ChunkResult(NamedTuple):
    """Which slots finished their episode in the chunk, and those episodes' results ([N] each)."""

    finished: jax.Array  # [N] bool
    fitness: jax.Array  # [N] float32
    descriptors: jax.Array  # [N, F] float32
    episode_lengths: jax.Array  # [N] int32


def make_chunk(episode: Episode, chunk_steps: int):
    """(jitted `init(num_slots) -> Slots`, jitted `chunk(slots, start [N] bool, genotypes [N, G], keys [N, 2],
    start_key [2] | None) -> (Slots, ChunkResult, ChunkRows)`), the slots donated. `start` marks the free slots
    given a new episode, which starts as `Episode.start` starts it; every slot then steps `Episode.step`."""
    if chunk_steps < 1:
        raise ValueError(f"chunk_steps must be >= 1, got {chunk_steps}")
    policy, episode_length = episode.policy, episode.length
    num_feet = len(episode.task.foot_geoms)

    @functools.partial(jax.jit, static_argnums=0)  # one program: op by op, MJX's reset is ~1,000 compiles
    def init(num_slots: int) -> Slots:
        genotypes = jnp.zeros((num_slots, policy.genotype_size), jnp.float32)
        keys = jnp.zeros((num_slots, 2), jnp.uint32)
        data, obs, action_key = jax.vmap(episode.start, in_axes=(0, None))(keys, None)
        return Slots(data, obs, genotypes, action_key, jnp.zeros(num_slots, jnp.int32), jnp.zeros(num_slots, bool),
                     jnp.zeros(num_slots, bool), jnp.zeros((num_slots, episode_length), jnp.float32),
                     jnp.zeros((num_slots, episode_length, num_feet), bool))

    def slot_chunk(slot: Slots, start: jax.Array, genotype: jax.Array, key: jax.Array, start_key: jax.Array | None):
        data, obs, action_key = episode.start(key, start_key)
        pick = lambda new, old: jnp.where(start, new, old)  # noqa: E731
        slot = Slots(jax.tree.map(pick, data, slot.data), pick(obs, slot.obs), pick(genotype, slot.genotypes),
                     pick(action_key, slot.action_key), pick(0, slot.t), slot.alive | start, slot.busy | start,
                     pick(jnp.zeros_like(slot.rewards), slot.rewards), slot.contacts & ~start)
        params = policy.unravel(slot.genotypes)

        def env_step(slot: Slots, _):
            step = episode.step(params, slot.data, slot.obs, slot.action_key, slot.t)
            action, out = step.action, step.out
            valid = slot.busy & slot.alive & (slot.t < episode_length)
            t = jnp.minimum(slot.t, episode_length - 1)
            alive = slot.alive & ~(out.terminated & valid)
            row = ChunkRows(slot.obs, action, out.reward, out.obs, out.terminated & valid,
                            valid & alive & (slot.t == episode_length - 1), valid, slot.t)
            slot = slot._replace(
                data=step.data, obs=out.obs, t=slot.t + valid, alive=alive,
                rewards=slot.rewards.at[t].set(jnp.where(valid, out.reward, slot.rewards[t])),
                contacts=slot.contacts.at[t].set(jnp.where(valid, step.contact, slot.contacts[t])))
            return slot, row

        slot, rows = jax.lax.scan(env_step, slot, None, length=chunk_steps)
        finished = slot.busy & (~slot.alive | (slot.t == episode_length))
        steps = jnp.maximum(slot.t, 1)
        result = ChunkResult(finished, jnp.sum(slot.rewards),
                             jnp.sum(slot.contacts, axis=0, dtype=jnp.float32) / steps, slot.t)
        valid = rows.valid
        rows = rows._replace(obs=jnp.where(valid[:, None], rows.obs, 0.0), actions=jnp.where(valid[:, None],
                                                                                             rows.actions, 0.0),
                             rewards=jnp.where(valid, rows.rewards, 0.0),
                             next_obs=jnp.where(valid[:, None], rows.next_obs, 0.0))
        return slot._replace(busy=slot.busy & ~finished), result, rows

    chunk = jax.jit(jax.vmap(slot_chunk, in_axes=(0, 0, 0, 0, None)), donate_argnums=0)
    return init, chunk


class Finished(NamedTuple):
    """The episodes a chunk finished, by the ids they were submitted under (host arrays, [K] each)."""

    ids: np.ndarray  # [K] int64
    fitness: np.ndarray  # [K] float32
    descriptors: np.ndarray  # [K, F] float32
    episode_lengths: np.ndarray  # [K] int32


class StreamedEpisodes(NamedTuple):
    """`evaluate`'s answer: results in the order of the genotypes, transitions as rows of every chunk."""

    evaluation: Evaluation  # fitness [B], descriptors [B, D], episode_lengths [B]
    rows: list[tuple[ChunkRows, np.ndarray]]  # per chunk: its rows (host arrays) and [N, C] episode index (-1: none)
    chunks: int
    slot_steps: int  # slots x steps advanced, busy or not
    env_steps: int  # the steps of episodes (what a fixed rollout would have counted as alive)


class StreamingEvaluator:
    """N slots of one episode definition, with the chunk compiled once for N.

    `submit(ids, genotypes, keys)` queues episodes; each `advance()` starts queued episodes in the free slots,
    runs one chunk and returns the episodes that ended in it, with the chunk's rows tagged by episode id.
    `evaluate(genotypes, keys)` streams a whole batch through the slots that way.
    """

    def __init__(self, episode: Episode, num_slots: int, chunk_steps: int, start_key: tuple[int, int] | None = None):
        if num_slots < 1:
            raise ValueError(f"num_slots must be >= 1, got {num_slots}")
        self.episode, self.task, self.policy = episode, episode.task, episode.policy
        self._start_key = None if start_key is None else jnp.asarray(check_start_key(start_key))
        self.episode_length, self.num_slots, self.chunk_steps = episode.length, int(num_slots), int(chunk_steps)
        init, self._chunk = make_chunk(episode, self.chunk_steps)
        self._slots = init(self.num_slots)
        self._no_genotypes = np.zeros((self.num_slots, self.policy.genotype_size), np.float32)
        self._no_keys = np.zeros((self.num_slots, 2), np.uint32)
        self._queue: collections.deque[tuple[int, np.ndarray, np.ndarray]] = collections.deque()
        self._episode_of = np.full(self.num_slots, -1, np.int64)  # the id of the episode each slot holds
        self.chunks = 0

    @property
    def queued(self) -> int:
        return len(self._queue)

    @property
    def running(self) -> int:
        return int(np.sum(self._episode_of >= 0))

    def compile(self) -> float:
        """Compile the chunk (or load it from the persistent cache) by running it once on the idle slots
        (which start no episode and hand nothing back); the seconds taken."""
        if self._queue or self.running:
            raise RuntimeError("compile runs a chunk on idle slots: call it before submitting episodes")
        start = time.perf_counter()
        self._slots = jax.block_until_ready(
            self._chunk(self._slots, np.zeros(self.num_slots, bool), self._no_genotypes, self._no_keys,
                        self._start_key)[0])
        return time.perf_counter() - start

    def submit(self, ids, genotypes, keys) -> None:
        """Queue episodes: int ids (how `advance` names them), [K, G] float32 genotypes, [K, 2] uint32 keys."""
        ids = np.asarray(ids, np.int64)
        genotypes = np.asarray(genotypes)
        keys = np.asarray(keys)
        self.episode.check_genotypes(genotypes)
        self.episode.check_keys(keys, len(genotypes))
        if ids.shape != (len(genotypes),):
            raise ValueError(f"ids must have shape [{len(genotypes)}], got {list(ids.shape)}")
        self._queue.extend(zip(ids.tolist(), genotypes, keys))

    def advance(self) -> tuple[Finished, ChunkRows, np.ndarray]:
        """One chunk: (the episodes it finished, its rows on the device, [N, C] episode id of each row or -1)."""
        start = np.zeros(self.num_slots, bool)
        new_genotypes, new_keys = self._no_genotypes.copy(), self._no_keys.copy()
        for slot in np.flatnonzero(self._episode_of < 0)[:len(self._queue)]:
            self._episode_of[slot], new_genotypes[slot], new_keys[slot] = self._queue.popleft()
            start[slot] = True
        self._slots, result, rows = self._chunk(self._slots, start, new_genotypes, new_keys, self._start_key)
        result = jax.device_get(result)
        tags = np.where(np.asarray(rows.valid), self._episode_of[:, None], -1)
        slots = np.flatnonzero(result.finished)
        finished = Finished(self._episode_of[slots], result.fitness[slots], result.descriptors[slots],
                            result.episode_lengths[slots])
        self._episode_of[slots] = -1
        self.chunks += 1
        return finished, rows, tags

    def evaluate(self, genotypes: np.ndarray, keys: np.ndarray, keep_rows: bool = True) -> StreamedEpisodes:
        """Every genotype's episode under its key, in order; [B, G] float32 genotypes, [B, 2] uint32 keys."""
        if self._queue or self.running:
            raise RuntimeError("evaluate needs idle slots: episodes submitted before are still queued or running")
        n = len(genotypes)
        self.submit(np.arange(n), genotypes, keys)
        fitness, lengths = np.zeros(n, np.float32), np.zeros(n, np.int32)
        descriptors = np.zeros((n, len(self.task.foot_geoms)), np.float32)
        rows, chunks, done = [], 0, 0
        while done < n:
            finished, chunk_rows, tags = self.advance()
            if keep_rows:
                rows.append((jax.device_get(chunk_rows), tags))
            fitness[finished.ids], descriptors[finished.ids] = finished.fitness, finished.descriptors
            lengths[finished.ids] = finished.episode_lengths
            done += len(finished.ids)
            chunks += 1
        return StreamedEpisodes(Evaluation(fitness, descriptors, lengths), rows, chunks,
                                chunks * self.chunk_steps * self.num_slots, int(lengths.sum()))
