"""The GAC variation operators as emitters (the shape QDax and pyribs share), one home for both loops.

An emitter asks for offspring, each with its origin, and is told how they did:

    init   B random policies: generation 0
    GA     iso+line (Vassiliades & Mouret 2018) on pairs of elites drawn uniformly from the filled cells:
           x + iso_sigma * N(0, I) + line_sigma * N(0, 1) * (y - x)                     -- stateless
    PG     G_PG Adam steps of the actor-critic's PG loss from each parent (`Learner.pg_offspring`); its state is the
           learner's, and it is told the offspring's transitions (the learner's replay, then its training)
    actor  the learner's greedy actor as one offspring (actor injection)

They compose by batch slicing, as QDax's PGA-ME does: of a batch of B, `Split.ga` GA offspring, then `Split.pg`
PG offspring, then `Split.actor` (0 or 1) actor, their parents taken from one selection of `Split.parents`
elites (2 per GA offspring, then 1 per PG offspring). Until the learner's replay holds a training batch a
batch is all GA (`ga_only`). A generation's randomness is `generation_keys(seed, g)` and its selection draws
`selection_uniforms`, mapped onto the filled cells by one rule (`archive_store.archive.cells_at`, and
`archive_store.mirror.select_at` on a device): the one-program generation (`Emitters.ask`, inside its program)
and the sync loop (the same parts, where their state lives) make the same offspring for a seed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from archive_store.archive import ORIGINS
from learner.gac import Learner, LearnerState
from learner.networks import PolicyNetwork

# The origins of offspring: their codes in the archive's one table
INIT, GA, PG, ACTOR = (ORIGINS.index(origin) for origin in ("init", "ga", "pg", "actor"))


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


def batch_split(batch_size: int, p_pg: float, actor_injection: bool) -> Split:
    """QDax's PGA-ME split of a batch: n_GA = round((1 - p_pg) B), and the greedy actor takes one of the other
    slots."""
    n_ga = int(round((1.0 - p_pg) * batch_size))
    n_actor = 1 if actor_injection and batch_size - n_ga > 0 else 0
    return Split(n_ga, batch_size - n_ga - n_actor, n_actor)


def ga_only(batch_size: int) -> Split:
    """The split of a batch made before the learner can vary (its replay holds no training batch): all GA."""
    return Split(batch_size, 0, 0)


class GenerationKeys(NamedTuple):
    """A generation's randomness: the random policies of generation 0 and GA's noise, PG variation, the
    evaluation's per-policy keys, the selection."""

    ga: jax.Array
    pg: jax.Array
    evaluation: jax.Array
    select: jax.Array


def generation_keys(seed_key: jax.Array, generation: jax.Array | int) -> GenerationKeys:
    """Generation `generation`'s keys of a run whose key is `seed_key` (`PRNGKey(seed)`): a pure function, so a
    resumed run needs no RNG state."""
    return GenerationKeys(*jax.random.split(jax.random.fold_in(seed_key, generation), 4))


def selection_uniforms(key: jax.Array, n: int) -> jax.Array:
    """[n] float32 draws in [0, 1), one per parent: `archive_store.archive.cells_at` makes them cells."""
    return jax.random.uniform(key, (n,), jnp.float32)


def iso_line(key: jax.Array, x: jax.Array, y: jax.Array, iso_sigma: float, line_sigma: float) -> jax.Array:
    """Iso+line offspring of parents `x` and `y` ([n, G] each): x + iso_sigma N(0, I) + line_sigma N(0, 1) (y - x)."""
    k_iso, k_line = jax.random.split(key)
    iso = iso_sigma * jax.random.normal(k_iso, x.shape, x.dtype)
    line = line_sigma * jax.random.normal(k_line, (x.shape[0], 1), x.dtype)
    return x + iso + line * (y - x)


class Offspring(NamedTuple):
    """One batch from `Emitters.ask`, in the batch's order (GA, PG, actor)."""

    genotypes: jax.Array  # [B, G] float32
    origins: jax.Array  # [B] int32: INIT, GA, PG or ACTOR
    parents: jax.Array  # [B, 2] int32: the parents' ids (-1: none; a PG offspring has one, the actor none)


# a selection: n -> (genotypes [n, G], ids [n]) of n elites drawn at `selection_uniforms(keys.select, n)`
Selector = Callable[[int], tuple[jax.Array, jax.Array]]


class Emitters:
    """Init, GA, PG and actor emitters over one learner, composed by batch slicing (pure: `ask` runs in jit)."""

    def __init__(self, policy: PolicyNetwork, split: Split, iso_sigma: float, line_sigma: float,
                 learner: Learner | None = None):
        if (split.pg or split.actor) and learner is None:
            raise ValueError(f"a split with PG or actor offspring ({split}) needs a learner")
        self.policy, self.split, self.learner = policy, split, learner
        self.iso_sigma, self.line_sigma = iso_sigma, line_sigma

    @property
    def batch_size(self) -> int:
        return self.split.size

    def ask(self, keys: GenerationKeys, select: Selector, learner_state: LearnerState | None,
            first: jax.Array | bool, learner_ready: jax.Array | bool) -> Offspring:
        """Generation 0's random policies where `first`, else a batch of `split` where the learner may vary, else
        an all-GA batch: the three made and one kept by masks (no conditional: a GPU would read its predicate)."""
        b = self.batch_size
        init = Offspring(self.policy.init_genotypes(keys.ga, b), jnp.full((b,), INIT, jnp.int32),
                         jnp.full((b, 2), -1, jnp.int32))
        batch = self.batch(ga_only(b), keys, select, learner_state)
        if self.learner is not None and (self.split.pg or self.split.actor):
            learned = self.batch(self.split, keys, select, learner_state)
            batch = jax.tree.map(lambda x, y: jnp.where(learner_ready, x, y), learned, batch)
        return jax.tree.map(lambda x, y: jnp.where(first, x, y), init, batch)

    def batch(self, split: Split, keys: GenerationKeys, select: Selector,
              learner_state: LearnerState | None) -> Offspring:
        """A batch of `split` from one selection of `split.parents` elites and the learner."""
        genotypes, ids = select(split.parents)
        ids = ids.astype(jnp.int32)
        n_ga, none = split.ga, jnp.full((split.pg + split.actor,), -1, jnp.int32)
        parts = [Offspring(iso_line(keys.ga, genotypes[:n_ga], genotypes[n_ga:2 * n_ga], self.iso_sigma,
                                    self.line_sigma),
                           jnp.full((n_ga,), GA, jnp.int32), jnp.stack([ids[:n_ga], ids[n_ga:2 * n_ga]], axis=1))]
        if split.pg:
            pg = self.learner.pg_offspring(learner_state, genotypes[2 * n_ga:], keys.pg)
            parts.append(Offspring(pg, jnp.full((split.pg,), PG, jnp.int32),
                                   jnp.stack([ids[2 * n_ga:], none[:split.pg]], axis=1)))
        if split.actor:
            parts.append(Offspring(self.learner.actor_genotype(learner_state)[None], jnp.full((1,), ACTOR, jnp.int32),
                                   jnp.full((1, 2), -1, jnp.int32)))
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *parts)
