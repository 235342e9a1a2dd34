"""The GAC variation operators as emitters (the shape QDax and pyribs share), one home for every pipeline.

An emitter asks for offspring, each with its origin, and is told how they did:

    GA     iso+line (Vassiliades & Mouret 2018) on pairs of elites drawn uniformly from the filled cells:
           x + iso_sigma * N(0, I) + line_sigma * N(0, 1) * (y - x)                     -- stateless
    PG     G_PG Adam steps of the actor-critic's PG loss from each parent (`Learner.pg_offspring`); its state is the
           learner's, and it is told the offspring's transitions (the learner's replay, then its training)
    actor  the learner's greedy actor as one offspring (actor injection)

`Emitters` composes them by batch slicing, as QDax's PGA-ME does: of a batch of B, `Split.ga` GA offspring,
then `Split.pg` PG offspring, then `Split.actor` (0 or 1) actor, in that order, their parents taken from one
selection of `Split.parents` elites (2 per GA offspring, then 1 per PG offspring). The sync loop runs the
parts where their state lives (GA in the driver, PG and the actor on the learner service); the streaming tick
runs `Emitters.ask` inside its own program, on the device mirror and the learner state it holds.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from learner.gac import Learner, LearnerState

# The origins of offspring, as the archive names them (`archive_store.archive.ORIGINS`, by index)
INIT, GA, PG, ACTOR = 0, 1, 2, 3


class Split(NamedTuple):
    """Offspring per emitter in one batch: `ga`, then `pg`, then `actor` (0 or 1)."""

    ga: int
    pg: int
    actor: int

    @property
    def size(self) -> int:
        return self.ga + self.pg + self.actor

    @property
    def parents(self) -> int:
        """Elites one batch selects: two per GA offspring, one per PG offspring."""
        return 2 * self.ga + self.pg

    def as_dict(self) -> dict[str, int]:
        return {"ga": self.ga, "pg": self.pg, "actor": self.actor}


def batch_split(batch_size: int, p_pg: float, actor_injection: bool, with_actor: bool = True) -> Split:
    """QDax's PGA-ME split of a batch: n_GA = round((1 - p_pg) B), and the greedy actor takes one of the other
    slots (`with_actor=False`: a batch made from a learner state whose actor is in an earlier batch already)."""
    n_ga = int(round((1.0 - p_pg) * batch_size))
    n_actor = 1 if actor_injection and batch_size - n_ga > 0 and with_actor else 0
    return Split(n_ga, batch_size - n_ga - n_actor, n_actor)


def ga_only(batch_size: int) -> Split:
    """The split of a batch made before the learner can vary (its replay holds no training batch): all GA."""
    return Split(batch_size, 0, 0)


def select_uniform(key: jax.Array, filled: jax.Array, n: int) -> jax.Array:
    """[n] int32 cells drawn uniformly, with replacement, from those where `filled` ([C] bool) is True (as
    `archive_store.archive.uniform_selector`; QDax's `repertoire.sample`). Cell 0 if none is filled."""
    counts = jnp.cumsum(filled.astype(jnp.int32))
    draws = jax.random.randint(key, (n,), 0, jnp.maximum(counts[-1], 1))
    return jnp.searchsorted(counts, draws, side="right").astype(jnp.int32)  # the draws-th filled cell (0-based)


def iso_line(key: jax.Array, x: jax.Array, y: jax.Array, iso_sigma: float, line_sigma: float) -> jax.Array:
    """Iso+line offspring of parents `x` and `y` ([n, G] each): x + iso_sigma N(0, I) + line_sigma N(0, 1) (y - x)."""
    k_iso, k_line = jax.random.split(key)
    iso = iso_sigma * jax.random.normal(k_iso, x.shape, x.dtype)
    line = line_sigma * jax.random.normal(k_line, (x.shape[0], 1), x.dtype)
    return x + iso + line * (y - x)


class Offspring(NamedTuple):
    """One batch from `Emitters.ask`, in the batch's order (GA, PG, actor)."""

    genotypes: jax.Array  # [B, G] float32
    origins: jax.Array  # [B] int32: GA, PG or ACTOR
    parents: jax.Array  # [B, 2] int32: the parents' ids (-1: none; a PG offspring has one, the actor none)


class Emitters:
    """GA, PG and actor emitters over one learner, composed by batch slicing (pure: `ask` runs inside jit).

    `ask` makes the batch of `split` when the learner may vary (its replay holds a training batch), else an
    all-GA batch, and gives the actor's slot to one more PG offspring when the learner's actor is not new since
    the last batch (one greedy actor per learner state). Its shapes are the same either way.
    """

    def __init__(self, split: Split, iso_sigma: float, line_sigma: float, learner: Learner | None = None):
        if (split.pg or split.actor) and learner is None:
            raise ValueError(f"a split with PG or actor offspring ({split}) needs a learner")
        self.split, self.iso_sigma, self.line_sigma, self.learner = split, iso_sigma, line_sigma, learner

    @property
    def batch_size(self) -> int:
        return self.split.size

    @property
    def num_parents(self) -> int:
        """Elites `ask` takes: 2 B for an all-GA batch (pairs x = [:B], y = [B:2B]), then one per learner slot."""
        return 2 * self.batch_size + (self.split.pg + self.split.actor if self.learner is not None else 0)

    def ask(self, key: jax.Array, parents: jax.Array, parent_ids: jax.Array, learner_state: LearnerState | None = None,
            learner_ready: jax.Array | bool = True, new_actor: jax.Array | bool = True) -> Offspring:
        """A batch from `num_parents` elites drawn uniformly (`parents` [P, G], their ids [P]) and the learner."""
        s, b = self.split, self.batch_size
        k_ga, k_pg = jax.random.split(key)
        ga = iso_line(k_ga, parents[:b], parents[b:2 * b], self.iso_sigma, self.line_sigma)  # an all-GA batch
        ga_parents = jnp.stack([parent_ids[:b], parent_ids[b:2 * b]], axis=1)
        all_ga = Offspring(ga, jnp.full((b,), GA, jnp.int32), ga_parents)
        if self.learner is None or not (s.pg or s.actor):
            return all_ga
        slots = s.pg + s.actor
        pg = self.learner.pg_offspring(learner_state, parents[2 * b:], k_pg)  # [slots, G]: the actor's slot too
        pg_parents = jnp.stack([parent_ids[2 * b:], jnp.full((slots,), -1, parent_ids.dtype)], axis=1)
        learned = Offspring(pg, jnp.full((slots,), PG, jnp.int32), pg_parents)
        if s.actor:
            actor = Offspring(self.learner.actor_genotype(learner_state)[None], jnp.full((1,), ACTOR, jnp.int32),
                              jnp.full((1, 2), -1, parent_ids.dtype))
            last = jax.tree.map(lambda a, p: jnp.where(new_actor, a, p[-1:]), actor, learned)
            learned = jax.tree.map(lambda x, y: jnp.concatenate([x[:-1], y]), learned, last)
        split = jax.tree.map(lambda x, y: jnp.concatenate([x[:s.ga], y]), all_ga, learned)
        return jax.tree.map(lambda x, y: jnp.where(learner_ready, x, y), split, all_ga)
