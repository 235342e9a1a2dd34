"""The archive's device mirror: the elites of an `Archive` as JAX arrays, with the archive's own insertion
rule, uniform selection and metrics, for the loop that keeps its archive on the accelerator
(`evaluators.generation`).

This is the one module of `archive_store` that uses JAX (the store, the server and the client never import
it). Insertion is `Archive.plan` + `effect` as scatters by cell, so a batch inserted here and the same batch
inserted into an `Archive` of the same elites decide alike:

    valid     fitness and descriptor finite
    cell      the tessellation's cell of the clipped descriptor (below)
    compete   the fittest valid candidate of each cell (the first on ties: a scatter-max, then a scatter-min
              of the positions that reach it)
    replace   the occupant, if the winner is strictly fitter (an empty cell holds -inf): NEW or IMPROVED
    ids       next_id + rank among the added candidates, in candidate order

Cells: a grid's are exact (each bin is found by comparing the descriptor with the smallest float32 at or
above each boundary, which is `Grid.cells`' float64 floor); a CVT's are the nearest centroid in float32
arithmetic, where `CVT.cells` measures distances in float64: they differ only where two centroids are as
near as float32 rounding (none in 3 x 10^7 descriptors of the 1,024-cell ant CVT, multiples of 1/T and
uniform draws, tested on this CPU), and a loop that sends its elites to the archive sees the archive's cell in
each answer.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from archive_store.archive import Status, origin_codes
from archive_store.tessellation import CVT, Grid, Tessellation


class DeviceCells(NamedTuple):
    """A tessellation as arrays: the bounds, and a CVT's centroids or a grid's per-dimension boundaries."""

    low: jax.Array  # [D] float32
    high: jax.Array  # [D] float32
    centroids: jax.Array | None  # [C, D] float32 (CVT)
    boundaries: jax.Array | None  # [D, M - 1] float32 (grid, M the most bins of a dimension; padded with +inf)
    cells_per_dim: jax.Array | None  # [D] int32 (grid)

    @staticmethod
    def of(tessellation: Tessellation) -> DeviceCells:
        low, high = jnp.asarray(tessellation.low), jnp.asarray(tessellation.high)
        if isinstance(tessellation, CVT):
            return DeviceCells(low, high, jnp.asarray(tessellation.centroids, jnp.float32), None, None)
        if not isinstance(tessellation, Grid):
            raise TypeError(f"a device mirror needs a CVT or a Grid, got {type(tessellation).__name__}")
        counts = tessellation.cells_per_dim
        bounds = np.full((len(counts), max(int(counts.max()) - 1, 1)), np.inf, np.float32)
        for d, n in enumerate(counts.tolist()):
            for j in range(1, n):  # the smallest float32 u with floor(float64(u) * n) >= j
                u = np.float32(j / n)
                while np.float64(u) * n < j:
                    u = np.nextafter(u, np.float32(np.inf))
                while np.float64(np.nextafter(u, np.float32(-np.inf))) * n >= j:
                    u = np.nextafter(u, np.float32(-np.inf))
                bounds[d, j - 1] = u
        return DeviceCells(low, high, None, jnp.asarray(bounds), jnp.asarray(counts, jnp.int32))

    def cells(self, descriptors: jax.Array) -> jax.Array:
        """[K] int32 cells of [K, D] descriptors (clipped to the bounds first, as the archive does)."""
        x = jnp.clip(descriptors, self.low, self.high)
        if self.centroids is not None:
            return jnp.argmin(jnp.sum(jnp.square(x[:, None, :] - self.centroids[None]), axis=-1), axis=1).astype(
                jnp.int32)
        unit = (x - self.low) / (self.high - self.low)
        bins = jnp.sum(unit[:, :, None] >= self.boundaries[None], axis=-1, dtype=jnp.int32)  # [K, D]
        bins = jnp.minimum(bins, self.cells_per_dim - 1)
        strides = jnp.cumprod(jnp.concatenate([self.cells_per_dim[1:], jnp.ones(1, jnp.int32)])[::-1])[::-1]
        return jnp.sum(bins * strides, axis=1).astype(jnp.int32)  # row-major, as np.ravel_multi_index


class Mirror(NamedTuple):
    """One elite per cell ([C] leading axes); an empty cell has fitness -inf and id -1."""

    genotypes: jax.Array  # [C, G] float32
    fitness: jax.Array  # [C] float32
    descriptors: jax.Array  # [C, D] float32 (clipped)
    ids: jax.Array  # [C] int32
    origin: jax.Array  # [C] int32 (indices into archive_store.archive.ORIGINS)
    generation: jax.Array  # [C] int32
    parents: jax.Array  # [C, 2] int32
    eval_key: jax.Array  # [C, 2] uint32
    next_id: jax.Array  # [] int32: the id the next added elite gets

    @property
    def filled(self) -> jax.Array:
        return self.ids >= 0


class Candidates(NamedTuple):
    """A batch to insert: [K] rows, those where `present` is False being no candidates at all."""

    genotypes: jax.Array  # [K, G]
    fitness: jax.Array  # [K]
    descriptors: jax.Array  # [K, D]
    present: jax.Array  # [K] bool
    origin: jax.Array  # [K] int32
    parents: jax.Array  # [K, 2] int32
    eval_key: jax.Array  # [K, 2] uint32


class Inserted(NamedTuple):
    """What `insert` did with each candidate."""

    status: jax.Array  # [K] int32: archive_store.archive.Status (NOT_ADDED where not present)
    cells: jax.Array  # [K] int32 (-1 where invalid or not present)
    ids: jax.Array  # [K] int32 (-1 where not added)


def empty(num_cells: int, genotype_size: int, descriptor_size: int) -> Mirror:
    c = num_cells
    return Mirror(jnp.zeros((c, genotype_size), jnp.float32), jnp.full((c,), -jnp.inf, jnp.float32),
                  jnp.zeros((c, descriptor_size), jnp.float32), jnp.full((c,), -1, jnp.int32),
                  jnp.zeros((c,), jnp.int32), jnp.full((c,), -1, jnp.int32), jnp.full((c, 2), -1, jnp.int32),
                  jnp.zeros((c, 2), jnp.uint32), jnp.zeros((), jnp.int32))


def insert(mirror: Mirror, tessellation: DeviceCells, candidates: Candidates,
           generation: jax.Array | int) -> tuple[Mirror, Inserted]:
    """Insert a batch as the archive does (module docstring): one pure function, for inside a jitted program."""
    c = candidates
    k, num_cells = c.fitness.shape[0], mirror.fitness.shape[0]
    valid = c.present & jnp.isfinite(c.fitness) & jnp.all(jnp.isfinite(c.descriptors), axis=1)
    cells = jnp.where(valid, tessellation.cells(jnp.where(valid[:, None], c.descriptors, 0.0)), -1)
    target = jnp.where(valid, cells, num_cells)  # past the end: dropped
    best = jnp.full((num_cells,), -jnp.inf, jnp.float32).at[target].max(c.fitness, mode="drop")
    reaches = valid & (c.fitness == best[jnp.maximum(cells, 0)])
    position = jnp.arange(k, dtype=jnp.int32)
    first = jnp.full((num_cells,), k, jnp.int32).at[jnp.where(reaches, cells, num_cells)].min(position, mode="drop")
    winner = reaches & (first[jnp.maximum(cells, 0)] == position)
    occupant = mirror.fitness[jnp.maximum(cells, 0)]
    added = winner & (c.fitness > occupant)
    ids = jnp.where(added, mirror.next_id + jnp.cumsum(added, dtype=jnp.int32) - 1, -1)
    status = jnp.where(added, jnp.where(mirror.ids[jnp.maximum(cells, 0)] < 0, Status.NEW, Status.IMPROVED),
                       jnp.where(c.present & ~valid, Status.INVALID, Status.NOT_ADDED)).astype(jnp.int32)
    at = jnp.where(added, cells, num_cells)
    put = lambda field, values: field.at[at].set(values.astype(field.dtype), mode="drop")  # noqa: E731
    descriptors = jnp.clip(c.descriptors, tessellation.low, tessellation.high)
    mirror = Mirror(put(mirror.genotypes, c.genotypes), put(mirror.fitness, c.fitness),
                    put(mirror.descriptors, descriptors), put(mirror.ids, ids), put(mirror.origin, c.origin),
                    put(mirror.generation, jnp.broadcast_to(generation, (k,))), put(mirror.parents, c.parents),
                    put(mirror.eval_key, c.eval_key), mirror.next_id + jnp.sum(added, dtype=jnp.int32))
    return mirror, Inserted(status, cells, ids)


def merge(mirror: Mirror, other: Mirror) -> Mirror:
    """Each cell's fitter elite of the two (`mirror`'s on ties): an archive read back into a mirror."""
    take = other.fitness > mirror.fitness
    pick = lambda a, b: jnp.where(take.reshape(take.shape + (1,) * (a.ndim - 1)), b, a)  # noqa: E731
    merged = jax.tree.map(pick, mirror._replace(next_id=None), other._replace(next_id=None))
    return merged._replace(next_id=jnp.maximum(mirror.next_id, other.next_id))


def select_at(mirror: Mirror, uniforms: jax.Array) -> jax.Array:
    """[n] int32 filled cells at `uniforms` ([n] float32 in [0, 1)): the floor(u x count)-th in cell order, as
    `archive_store.archive.cells_at` (float32 arithmetic on both sides: the same draws give the same cells);
    cell 0 while the mirror is empty."""
    counts = jnp.cumsum(mirror.filled.astype(jnp.int32))
    count = counts[-1]
    rank = jnp.minimum((uniforms * count.astype(jnp.float32)).astype(jnp.int32), jnp.maximum(count - 1, 0))
    return jnp.searchsorted(counts, rank, side="right").astype(jnp.int32)  # the rank-th filled cell (from 0)


class Metrics(NamedTuple):
    qd_score: jax.Array
    coverage: jax.Array  # % of the cells
    max_fitness: jax.Array  # -inf while empty
    mean_fitness: jax.Array  # nan while empty
    num_elites: jax.Array


def metrics(mirror: Mirror, qd_offset: float) -> Metrics:
    """`Archive.metrics` of the mirror (float32 sums: the archive's are float64)."""
    filled = mirror.filled
    n = jnp.sum(filled, dtype=jnp.int32)
    fitness = jnp.where(filled, mirror.fitness, 0.0)
    total = jnp.sum(fitness)
    return Metrics(total + qd_offset * n, 100.0 * n / filled.shape[0], jnp.max(mirror.fitness),
                   jnp.where(n > 0, total / jnp.maximum(n, 1), jnp.nan), n)


def from_rows(rows: dict, num_cells: int, genotype_size: int, descriptor_size: int) -> Mirror:
    """A mirror holding the elites of `rows` (as `Archive.rows(cells, genotypes=True)` or a query with genotypes
    gives them), host arrays in, device arrays out; `next_id` one past the largest id."""
    m = jax.tree.map(np.asarray, empty(num_cells, genotype_size, descriptor_size))
    cells = np.asarray(rows["cells"], np.int64)
    fields = {"genotypes": "genotypes", "fitness": "fitness", "descriptors": "descriptors", "ids": "ids",
              "origin": "origin", "generation": "generation", "parents": "parents", "eval_key": "eval_key"}
    rows = {**rows, "origin": origin_codes(rows["origin"], len(cells))}  # names (a service's query) or codes
    arrays = {}
    for name, key in fields.items():
        array = np.array(getattr(m, name))
        array[cells] = np.asarray(rows[key]).astype(array.dtype)
        arrays[name] = array
    next_id = int(np.max(rows["ids"])) + 1 if len(cells) else 0
    return jax.device_put(Mirror(**arrays, next_id=np.int32(next_id)))
