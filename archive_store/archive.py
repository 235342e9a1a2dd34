"""The MAP-Elites archive: one elite per cell, batched vectorized insertion, selection, metrics, export."""

from __future__ import annotations

import enum
import hashlib
import time
from collections.abc import Callable, Sequence

import numpy as np

from archive_store.tessellation import Tessellation

ORIGINS = ("init", "ga", "pg", "actor")
UNKNOWN = -1  # an elite's eval_key / eval_slot where the inserter did not record them


class Status(enum.IntEnum):
    """What happened to one insertion candidate."""

    NEW = 0  # filled an empty cell
    IMPROVED = 1  # replaced a strictly less fit elite
    NOT_ADDED = 2  # the cell's elite (or a fitter candidate of the same batch) is at least as fit
    INVALID = 3  # NaN/inf fitness or descriptor


class InsertResult:
    """Per-candidate statuses, cells and new elite ids (-1 where not added); `index`, where the inserter
    sent only some candidates of its batch, their positions in it; `metrics`, the archive's `metrics()` just
    after the insert (what a repeat of its request is answered with, however the archive changed since)."""

    def __init__(self, status: np.ndarray, cells: np.ndarray, ids: np.ndarray, index: np.ndarray | None = None,
                 metrics: dict | None = None):
        self.status, self.cells, self.ids, self.index, self.metrics = status, cells, ids, index, metrics

    def count(self, status: Status) -> int:
        return int(np.sum(self.status == status))


def origin_names(codes) -> np.ndarray:
    """The names (`ORIGINS`) of origin codes, a str array: what an elite's origin is called wherever a person
    (or a user's code) reads it."""
    return np.array([ORIGINS[int(code)] for code in codes], dtype=f"<U{max(map(len, ORIGINS))}")


def origin_codes(origin: str | Sequence[str] | np.ndarray, b: int) -> np.ndarray:
    """uint8 [b] codes (indices into ORIGINS) of one origin for every row, or of one origin per row
    (names or codes)."""
    if isinstance(origin, str):
        if origin not in ORIGINS:
            raise ValueError(f"origin must be one of {list(ORIGINS)}, got {origin!r}")
        return np.full(b, ORIGINS.index(origin), np.uint8)
    values = np.asarray(origin)
    if values.shape != (b,):
        raise ValueError(f"origins must have shape [{b}] (one per candidate), got {list(values.shape)}")
    if values.dtype.kind in "US":
        unknown = sorted(set(values.tolist()) - set(ORIGINS))
        if unknown:
            raise ValueError(f"origins must be in {list(ORIGINS)}, got {unknown[0]!r}")
        return np.array([ORIGINS.index(o) for o in values.tolist()], np.uint8)
    if values.dtype.kind not in "iu" or (b and (values.min() < 0 or values.max() >= len(ORIGINS))):
        raise ValueError(f"origin codes must be integers in [0, {len(ORIGINS) - 1}] (indices into {list(ORIGINS)})")
    return values.astype(np.uint8)


def table_of(rows: dict) -> list[dict]:
    """Elite rows (as `Archive.rows` or a remote query gives them) as records: cell, id, fitness, d0..,
    generation, origin, parent_0, parent_1, inserted_at, eval_key_0, eval_key_1, eval_slot, eval_batch."""
    table, origins = [], origin_names(origin_codes(rows["origin"], len(rows["cells"])))
    for i in range(len(rows["cells"])):
        record = {"cell": int(rows["cells"][i]), "id": int(rows["ids"][i]), "fitness": float(rows["fitness"][i])}
        record.update({f"d{j}": float(v) for j, v in enumerate(rows["descriptors"][i])})
        record.update({"generation": int(rows["generation"][i]), "origin": origins[i],
                       "parent_0": int(rows["parents"][i][0]), "parent_1": int(rows["parents"][i][1]),
                       "inserted_at": float(rows["inserted_at"][i]),
                       "eval_key_0": int(rows["eval_key"][i][0]), "eval_key_1": int(rows["eval_key"][i][1]),
                       "eval_slot": int(rows["eval_slot"][i][0]), "eval_batch": int(rows["eval_slot"][i][1])})
        table.append(record)
    return table


def batch_digest(genotypes, fitness, descriptors, origin="ga", generation: int = 0, parents=None, eval_key=None,
                 eval_slot=None) -> str:
    """A digest of what an insert says (32 hex digits), which a retried request id is checked against: its
    fitness, descriptors, origins, generation, parents, evaluation keys and slots, and every 64th weight of
    each genotype (all of them would cost more than the insert: 3 MB for 128 ant policies)."""
    b = len(fitness)
    h = hashlib.blake2b(digest_size=16)
    for part in (np.asarray(fitness, "<f4"), np.asarray(descriptors, "<f4"), np.asarray(genotypes, "<f4")[:, ::64],
                 origin_codes(origin, b), np.asarray([generation], "<i8"), _pairs("parents", parents, b),
                 _pairs("eval_key", eval_key, b), _pairs("eval_slot", eval_slot, b)):
        part = np.ascontiguousarray(part)
        h.update(repr(part.shape).encode())
        h.update(part.tobytes())
    return h.hexdigest()


def _pairs(name: str, value, b: int) -> np.ndarray:
    """An int64 [b, 2] per-candidate field, -1 (unknown) when None."""
    if value is None:
        return np.full((b, 2), UNKNOWN, np.int64)
    value = np.asarray(value)
    if value.shape != (b, 2) or value.dtype.kind not in "iu":
        raise ValueError(f"{name} must be integers of shape [{b}, 2], got {value.dtype} {list(value.shape)}")
    return value.astype(np.int64)


def result_of(status: np.ndarray, cells: np.ndarray, effect: dict) -> InsertResult:
    ids = np.full(len(status), -1, np.int64)
    ids[status <= Status.IMPROVED] = effect["ids"]
    return InsertResult(status, cells, ids)


def best_per_cell(candidates: np.ndarray, fitness: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Among `candidates` (indices), the fittest of each cell, the first on ties; in cell order."""
    if not len(candidates):
        return candidates
    order = candidates[np.lexsort((candidates, -fitness[candidates], cells[candidates]))]
    first = np.ones(len(order), bool)
    first[1:] = cells[order][1:] != cells[order][:-1]
    return order[first]


def plan_insert(tessellation: Tessellation, fitness, descriptors, elite_fitness: np.ndarray, elite_ids: np.ndarray,
                valid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The insert decision, a pure function: each candidate's status and cell (-1 where INVALID) against the
    elites' fitness and ids per cell (-inf and -1 where empty). A candidate with a NaN or infinite fitness or
    descriptor (or False in `valid`) is INVALID; within the batch the fittest candidate of each cell competes
    (the first on ties) and replaces the occupant only if strictly fitter: NEW in an empty cell, IMPROVED
    in a filled one. `Archive.plan` decides with it, and `ArchiveClient.insert` against the elites it last
    saw (a lower bound: elites only get fitter), so that it sends only the candidates that may be added."""
    fitness = np.asarray(fitness, np.float32)
    descriptors = np.asarray(descriptors, np.float32)
    ok = np.isfinite(fitness) & np.all(np.isfinite(descriptors), axis=1)
    if valid is not None:
        ok &= valid
    cells = np.full(len(fitness), -1, np.int64)
    cells[ok] = tessellation.cells(descriptors[ok])
    status = np.full(len(fitness), Status.NOT_ADDED, np.int8)
    status[~ok] = Status.INVALID
    best = best_per_cell(np.flatnonzero(ok), fitness, cells)
    if len(best):
        winners = best[fitness[best] > elite_fitness[cells[best]]]
        status[winners] = np.where(elite_ids[cells[winners]] < 0, Status.NEW, Status.IMPROVED)
    return status, cells


def uniform_selector(rng: np.random.Generator, filled_cells: np.ndarray, n: int) -> np.ndarray:
    """n cells drawn uniformly, with replacement, from the filled ones."""
    return filled_cells[rng.integers(0, len(filled_cells), n)]


def cells_at(filled_cells: np.ndarray, uniforms: np.ndarray) -> np.ndarray:
    """The filled cells (ascending) at `uniforms` ([n] float32 in [0, 1)): the floor(u x count)-th, in float32
    arithmetic, so that `archive_store.mirror.select_at` on a device draws the same cells from the same draws."""
    count = len(filled_cells)
    rank = (np.asarray(uniforms, np.float32) * np.float32(count)).astype(np.int64)
    return filled_cells[np.minimum(rank, count - 1)]


class Archive:
    """Elites stored densely, one row per cell (genotype rows of empty cells are never read).

    `qd_offset` is added per filled cell in the QD-score, so that it grows with every filled cell even for
    tasks whose fitness can be negative.

    Besides its genotype, fitness and descriptor, an elite keeps where it came from (`generation`,
    `origin`, `parents`, `inserted_at`) and how it was evaluated: `eval_key` (the per-policy PRNG key, two
    uint32 words) and `eval_slot` (its index in the evaluator's batch and that batch's size), which is what
    an exact playback needs (see `services.run.playback`); -1 where the inserter gave none.
    """

    def __init__(self, tessellation: Tessellation, genotype_size: int, qd_offset: float = 0.0,
                 selector: Callable[[np.random.Generator, np.ndarray, int], np.ndarray] = uniform_selector):
        if genotype_size < 1:
            raise ValueError(f"genotype_size must be >= 1, got {genotype_size}")
        n, d = tessellation.num_cells, tessellation.descriptor_size
        self.tessellation = tessellation
        self.genotype_size = int(genotype_size)
        self.qd_offset = float(qd_offset)
        self.selector = selector
        self.genotypes = np.zeros((n, genotype_size), np.float32)  # calloc'd: untouched rows cost nothing
        self.fitness = np.full(n, -np.inf, np.float32)
        self.descriptors = np.zeros((n, d), np.float32)
        self.ids = np.full(n, -1, np.int64)
        self.generation = np.full(n, -1, np.int64)
        self.origin = np.zeros(n, np.uint8)
        self.parents = np.full((n, 2), -1, np.int64)
        self.inserted_at = np.zeros(n, np.float64)
        self.eval_key = np.full((n, 2), UNKNOWN, np.int64)
        self.eval_slot = np.full((n, 2), UNKNOWN, np.int64)
        self.next_id = 0

    # ---- insertion ---------------------------------------------------------------------------

    def check_batch(self, genotypes, fitness, descriptors) -> None:
        """Raise ValueError unless the shapes agree (values are checked per candidate: INVALID)."""
        b = len(fitness)
        if np.shape(fitness) != (b,):
            raise ValueError(f"fitness must have shape [B], got {list(np.shape(fitness))}")
        if np.shape(descriptors) != (b, self.tessellation.descriptor_size):
            raise ValueError(f"descriptors must have shape [{b}, {self.tessellation.descriptor_size}], "
                             f"got {list(np.shape(descriptors))}")
        if genotypes is not None and np.shape(genotypes) != (b, self.genotype_size):
            raise ValueError(f"genotypes must have shape [{b}, {self.genotype_size}], got {list(np.shape(genotypes))}")

    def plan(self, fitness: np.ndarray, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Statuses and cells of a batch, without changing anything (`plan_insert` against this archive)."""
        return plan_insert(self.tessellation, fitness, descriptors, self.fitness, self.ids)

    def effect(self, status: np.ndarray, cells: np.ndarray, genotypes, fitness, descriptors,
               origin: str | Sequence[str] | np.ndarray = "ga", generation: int = 0, parents=None, eval_key=None,
               eval_slot=None, now: float | None = None) -> dict[str, np.ndarray]:
        """The rows a planned insert writes: what the journal records and `apply` replays.

        `origin`: one origin for the batch or one per candidate. `parents`, `eval_key`, `eval_slot`: [B, 2]
        each, or None (-1). `genotypes` rows are read only for candidates that are added (others may be
        absent: None).
        """
        b = len(status)
        origins = origin_codes(origin, b)
        parents, eval_key, eval_slot = (_pairs(name, value, b) for name, value in
                                        (("parents", parents), ("eval_key", eval_key), ("eval_slot", eval_slot)))
        added = np.flatnonzero(status <= Status.IMPROVED)
        n = len(added)
        return {
            "cells": cells[added],
            "ids": self.next_id + np.arange(n, dtype=np.int64),
            "genotypes": np.asarray(genotypes, np.float32)[added] if n else np.zeros((0, self.genotype_size),
                                                                                     np.float32),
            "fitness": np.asarray(fitness, np.float32)[added],
            "descriptors": self.tessellation.clip(np.asarray(descriptors, np.float32)[added]),
            "generation": np.full(n, generation, np.int64),
            "origin": origins[added],
            "parents": parents[added],
            "inserted_at": np.full(n, time.time() if now is None else now, np.float64),
            "eval_key": eval_key[added],
            "eval_slot": eval_slot[added],
        }

    def apply(self, effect: dict[str, np.ndarray]) -> None:
        """Write the rows of an `effect` (idempotent for the same effect on the same state). Effects written
        before an elite recorded its evaluation (no `eval_key`, `eval_slot`) leave those unknown (-1)."""
        c = np.asarray(effect["cells"], np.int64)
        for f in self.STATE_FIELDS:
            getattr(self, f)[c] = effect[f] if f in effect else UNKNOWN
        if len(c):
            self.next_id = max(self.next_id, int(np.max(effect["ids"])) + 1)

    def insert(self, genotypes, fitness, descriptors, origin: str | Sequence[str] | np.ndarray = "ga",
               generation: int = 0, parents=None, eval_key=None, eval_slot=None) -> InsertResult:
        """Insert a batch: plan, then apply. Returns each candidate's status, cell and new id (or -1)."""
        fitness = np.asarray(fitness, np.float32)
        descriptors = np.asarray(descriptors, np.float32)
        self.check_batch(genotypes, fitness, descriptors)
        status, cells = self.plan(fitness, descriptors)
        effect = self.effect(status, cells, genotypes, fitness, descriptors, origin, generation, parents, eval_key,
                             eval_slot)
        self.apply(effect)
        return result_of(status, cells, effect)

    # ---- reading -----------------------------------------------------------------------------

    @property
    def filled_cells(self) -> np.ndarray:
        return np.flatnonzero(self.ids >= 0)

    @property
    def num_elites(self) -> int:
        return int(np.sum(self.ids >= 0))

    def select(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n cells chosen by the selector among the filled ones (uniform by default)."""
        filled = self.filled_cells
        if len(filled) == 0:
            raise LookupError("the archive is empty: nothing to select")
        return self.selector(rng, filled, int(n))

    def select_at(self, uniforms: np.ndarray) -> np.ndarray:
        """The filled cells at `uniforms` (`cells_at`): a selection whose draws the caller made."""
        filled = self.filled_cells
        if len(filled) == 0:
            raise LookupError("the archive is empty: nothing to select")
        return cells_at(filled, uniforms)

    def metrics(self) -> dict:
        filled = self.filled_cells
        fit = self.fitness[filled].astype(np.float64)
        return {
            "qd_score": float(np.sum(fit) + self.qd_offset * len(filled)),
            "coverage": 100.0 * len(filled) / self.tessellation.num_cells,
            "max_fitness": float(fit.max()) if len(fit) else None,
            "mean_fitness": float(fit.mean()) if len(fit) else None,
            "num_elites": len(filled),
            "num_cells": self.tessellation.num_cells,
        }

    # ---- queries: the cells of the elites asked for (filled cells only), for `rows` -------------

    def in_cells(self, cells) -> np.ndarray:
        """The filled ones of `cells` (ids in [0, num_cells), else a ValueError), in the order given."""
        cells = np.asarray(cells, np.int64).reshape(-1)
        n = self.tessellation.num_cells
        if len(cells) and (cells.min() < 0 or cells.max() >= n):
            raise ValueError(f"cells must be in [0, {n - 1}]")
        return cells[self.ids[cells] >= 0]

    def nearest(self, descriptor, k: int = 1) -> np.ndarray:
        """The `k` elites whose stored descriptors are nearest to `descriptor` (Euclidean), nearest first,
        the lower cell first on ties."""
        filled = self.filled_cells
        dist = np.linalg.norm(self.descriptors[filled] - np.asarray(descriptor, np.float32), axis=1)
        return filled[np.argsort(dist, kind="stable")[:k]]

    def top(self, k: int = 1) -> np.ndarray:
        """The `k` fittest elites, fittest first, the lower cell first on ties."""
        filled = self.filled_cells
        return filled[np.argsort(-self.fitness[filled], kind="stable")[:k]]

    def in_box(self, low, high) -> np.ndarray:
        """The elites whose stored descriptors lie in [low, high] (every dimension, bounds included)."""
        filled = self.filled_cells
        d = self.descriptors[filled]
        return filled[np.all((d >= np.asarray(low, np.float32)) & (d <= np.asarray(high, np.float32)), axis=1)]

    def rows(self, cells: np.ndarray, genotypes: bool = False) -> dict[str, np.ndarray]:
        """The elites of `cells` (filled ones) as columns."""
        cells = np.asarray(cells, np.int64)
        out = {
            "cells": cells, "ids": self.ids[cells], "fitness": self.fitness[cells],
            "descriptors": self.descriptors[cells], "generation": self.generation[cells],
            "origin": self.origin[cells], "parents": self.parents[cells], "inserted_at": self.inserted_at[cells],
            "eval_key": self.eval_key[cells], "eval_slot": self.eval_slot[cells],
        }
        if genotypes:
            out["genotypes"] = self.genotypes[cells]
        return out

    def to_table(self) -> list[dict]:
        """One row per elite: cell, fitness, descriptor columns d0..d{D-1}, metadata."""
        return table_of(self.rows(self.filled_cells))

    def description(self) -> dict:
        """What never changes for this archive: sizes, the descriptor bounds, the tessellation, the QD offset
        and the origin names (a service's `Info`, with its store's info)."""
        t = self.tessellation
        return {"genotype_size": self.genotype_size, "descriptor_size": t.descriptor_size,
                "descriptor_bounds": [t.low.tolist(), t.high.tolist()], "num_cells": t.num_cells,
                "tessellation": t.to_dict(), "qd_offset": self.qd_offset, "origins": list(ORIGINS)}

    # ---- state -------------------------------------------------------------------------------

    STATE_FIELDS = ("genotypes", "fitness", "descriptors", "ids", "generation", "origin", "parents", "inserted_at",
                    "eval_key", "eval_slot")

    def state(self) -> dict[str, np.ndarray]:
        """Arrays that, with the tessellation and `next_id`, are the whole archive (filled rows only)."""
        filled = self.filled_cells
        return {"cells": filled, "next_id": np.int64(self.next_id),
                **{f: getattr(self, f)[filled] for f in self.STATE_FIELDS}}

    def restore(self, state: dict) -> None:
        """Load a `state()` into this (empty) archive."""
        self.apply(state)
        self.next_id = int(state["next_id"])
