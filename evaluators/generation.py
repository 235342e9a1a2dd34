"""A GAC generation as one jitted program on one device (the Podracer "Anakin" shape, QDax's `MAPElites.update`).

Its state (`GenerationState`) is donated from one generation to the next and never leaves the device: the
archive's mirror (`archive_store.mirror`), the learner's state with its replay, the generation's number and the
run's key. One generation, in sync's order and with sync's randomness (`learner.emitters.generation_keys`):

    select    2 n_ga + n_pg parents from the mirror at the generation's `selection_uniforms` (2 B while the
              learner's replay holds no training batch)
    vary      the emitters (`Emitters.ask`): B random policies in generation 0, else GA iso+line, PG variation
              and the greedy actor, or all GA before the learner may vary; kept by masks
    evaluate  the B offspring for T steps (`evaluators.rollout.rollout_function`: the rollout of the sync loop's
              workers), every one from the run's start state
    insert    the whole batch into the mirror, by the archive's own rule (`archive_store.mirror.insert`)
    learn     the episodes' valid steps into the replay, then G loops of G_critic critic and G_actor actor steps

Masks where a branch depends on data and static loop counts, so the program holds no conditional and no
while loop (on a GPU each would be a blocking predicate read: `learner.runtime.transfers.program_counts`). It returns a
fixed-size `Report` (the offspring's results, kilobytes, and the genotypes of those the mirror took), which the
host reads while the next generation runs (`services.run.device_loop`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from archive_store import mirror as mirrors
from archive_store.archive import Status
from archive_store.mirror import DeviceCells, Mirror
from evaluators.episode import Episode
from evaluators.evaluation import check_start_key
from evaluators.rollout import rollout_function
from learner.emitters import Emitters, generation_keys, selection_uniforms
from learner.gac import Learner, LearnerState
from learner.runtime.programs import cached_jit


class GenerationState(NamedTuple):
    mirror: Mirror
    learner: LearnerState | None
    generation: jax.Array  # [] int32: the generation the program runs next
    seed_key: jax.Array  # [2] uint32: PRNGKey(seed), the run's randomness (`generation_keys`)
    start: Any  # (mjx.Data, obs): the run's one start state, made once (`initial_state`); None: each from its key


class Report(NamedTuple):
    """What the host reads of a generation: [B] rows in the batch's order, then the added elites' genotypes."""

    generation: jax.Array  # [] int32
    fitness: jax.Array  # [B] float32
    descriptors: jax.Array  # [B, D] float32
    length: jax.Array  # [B] int32: the episode's steps (its rows in the replay)
    origin: jax.Array  # [B] int32 (archive_store.archive.ORIGINS)
    parents: jax.Array  # [B, 2] int32: the parents' elite ids (-1: none)
    eval_key: jax.Array  # [B, 2] uint32: the per-policy evaluation key
    status: jax.Array  # [B] int32: the mirror's decision (archive_store.archive.Status)
    cell: jax.Array  # [B] int32
    ids: jax.Array  # [B] int32: the new elite's id (-1: not added)
    num_added: jax.Array  # [] int32
    added: jax.Array  # [A] int32: the rows added, in batch order (-1: padding); A = min(B, cells)
    genotypes: jax.Array  # [A, G] float32: their genotypes (the host reads the first num_added)
    archive: mirrors.Metrics  # of the mirror after the insert
    losses: dict  # the learner's mean losses over the generation's loops
    replay_size: jax.Array  # [] int32


@dataclasses.dataclass(frozen=True, eq=False)
class GenerationSpec:
    """What fixes the generation's program (all static)."""

    episode: Episode
    emitters: Emitters
    cells: DeviceCells
    qd_offset: float
    num_loops: int  # G: learner loops per generation
    start_key: tuple[int, int] | None = None  # the run's one start state; None: each episode from its own key

    def __post_init__(self) -> None:
        if self.num_loops < 0:
            raise ValueError(f"num_loops must be >= 0, got {self.num_loops}")
        if self.start_key is not None:
            object.__setattr__(self, "start_key", tuple(int(k) for k in check_start_key(self.start_key)))

    @property
    def batch_size(self) -> int:
        return self.emitters.batch_size

    @property
    def identity(self) -> str:
        """Everything that fixes the generation's program (`learner.runtime.programs.cached_jit`)."""
        cells = hashlib.sha256(repr([None if x is None else (np.shape(x), np.asarray(x).tobytes())
                                     for x in self.cells]).encode()).hexdigest()
        e, learner = self.emitters, self.learner
        return (f"generation of {self.episode.identity} split {e.split} iso {e.iso_sigma!r} line {e.line_sigma!r} "
                f"{learner.identity if learner else 'no learner'} cells {cells} qd_offset {self.qd_offset!r} "
                f"loops {self.num_loops} start_key {self.start_key}")

    def program(self):
        """The generation, jitted with its state donated, its trace kept on disk (a run of this spec traced before
        loads it: seconds of Python tracing an MJX episode and the learner saved)."""
        return cached_jit(functools.partial(generation, self), self.identity, donate_argnums=(0,))

    @property
    def learner(self) -> Learner | None:
        return self.emitters.learner


def initial_state(spec: GenerationSpec, mirror: Mirror, learner: LearnerState | None, generation: int,
                  seed: int) -> GenerationState:
    """The state of a run at `generation` (its mirror and learner as given), its start state made here."""
    start_state = cached_jit(spec.episode.start_state, f"start state of {spec.episode.identity}")
    start = None if spec.start_key is None else start_state(jnp.asarray(spec.start_key, jnp.uint32))
    return GenerationState(mirror, learner, jnp.asarray(generation, jnp.int32), jax.random.PRNGKey(seed), start)


def generation(spec: GenerationSpec, state: GenerationState) -> tuple[GenerationState, Report]:
    """One generation (module docstring): the pure function the run jits, its state donated."""
    b, learner, mirror = spec.batch_size, spec.learner, state.mirror
    keys = generation_keys(state.seed_key, state.generation)

    def select(n: int):
        cells = mirrors.select_at(mirror, selection_uniforms(keys.select, n))
        return mirror.genotypes[cells], mirror.ids[cells]

    ready = learner is not None and state.learner.replay.size >= learner.config.minibatch_size
    offspring = spec.emitters.ask(keys, select, state.learner, state.generation == 0, ready)
    eval_keys = jax.random.split(keys.evaluation, b)
    start = state.start if spec.start_key is not None else None
    rollout = rollout_function(spec.episode, fixed_start=spec.start_key is not None)
    evaluation, transitions = rollout(offspring.genotypes, eval_keys, start)
    candidates = mirrors.Candidates(offspring.genotypes, evaluation.fitness, evaluation.descriptors,
                                    jnp.ones((b,), bool), offspring.origins, offspring.parents, eval_keys)
    mirror, inserted = mirrors.insert(mirror, spec.cells, candidates, state.generation)
    learner_state, losses, replay_size = state.learner, {}, jnp.zeros((), jnp.int32)
    if learner is not None:
        learner_state = learner.add_episode_transitions(learner_state, transitions)
        if spec.num_loops:
            learner_state, losses = learner.update(learner_state, num_loops=spec.num_loops)
        replay_size = learner_state.replay.size
    a = min(b, mirror.fitness.shape[0])  # the most one insert can add: one per cell, one per offspring
    added = inserted.status <= Status.IMPROVED
    rows = jnp.nonzero(added, size=a, fill_value=b)[0]
    genotypes = jnp.where((rows < b)[:, None], offspring.genotypes[jnp.minimum(rows, b - 1)], 0.0)
    report = Report(state.generation, evaluation.fitness, evaluation.descriptors, evaluation.episode_lengths,
                    offspring.origins, offspring.parents, eval_keys, inserted.status, inserted.cells, inserted.ids,
                    jnp.sum(added, dtype=jnp.int32), jnp.where(rows < b, rows, -1).astype(jnp.int32), genotypes,
                    mirrors.metrics(mirror, spec.qd_offset), losses, replay_size)
    return GenerationState(mirror, learner_state, state.generation + 1, state.seed_key, state.start), report


def merge_mirror(state: GenerationState, other: Mirror) -> GenerationState:
    """`state` with an archive read back into its mirror (each cell's fitter elite): another writer's elites."""
    return state._replace(mirror=mirrors.merge(state.mirror, other))
