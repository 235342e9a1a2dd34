"""The archive's device mirror decides every batch as the archive does, cell by cell, and selects uniformly."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from archive_store import mirror as mirrors
from archive_store.archive import Archive, Status
from archive_store.tessellation import CVT, Grid

G = 3  # genotype size
GRID, CVT_16 = Grid([4, 5]), CVT(16, 2, seed=3, samples=2000)
_insert = jax.jit(mirrors.insert)


def _both(tessellation):
    archive = Archive(tessellation, G, qd_offset=2.0)
    mirror = mirrors.empty(tessellation.num_cells, G, tessellation.descriptor_size)
    return archive, mirror, mirrors.DeviceCells.of(tessellation)


def _candidates(fitness, descriptors, present=None):
    k = len(fitness)
    genotypes = np.arange(k * G, dtype=np.float32).reshape(k, G) + np.asarray(fitness, np.float32)[:, None]
    return genotypes, mirrors.Candidates(
        jnp.asarray(genotypes), jnp.asarray(fitness, jnp.float32), jnp.asarray(descriptors, jnp.float32),
        jnp.ones(k, bool) if present is None else jnp.asarray(present), jnp.full(k, 1, jnp.int32),
        jnp.full((k, 2), -1, jnp.int32), jnp.zeros((k, 2), jnp.uint32))


def _agree(archive: Archive, mirror: mirrors.Mirror) -> None:
    m = jax.device_get(mirror)
    np.testing.assert_array_equal(m.ids, archive.ids.astype(np.int32))
    filled = archive.ids >= 0
    np.testing.assert_array_equal(m.fitness[filled], archive.fitness[filled])
    np.testing.assert_array_equal(m.genotypes[filled], archive.genotypes[filled])
    np.testing.assert_array_equal(m.descriptors[filled], archive.descriptors[filled])
    assert int(m.next_id) == archive.next_id


batches = st.lists(st.lists(st.tuples(st.one_of(st.floats(-5, 5, width=32), st.just(np.nan), st.just(2.0)),
                                      st.integers(0, 20), st.integers(0, 20)), min_size=1, max_size=12),
                   min_size=1, max_size=6)


@settings(deadline=None, max_examples=60)
@given(batches, st.sampled_from(["grid", "cvt"]))
def test_a_sequence_of_batches_ends_in_the_archives_elites(sequence, kind):
    """Ties (2.0 twice), NaN fitness, several candidates per cell, descriptors on the grid's boundaries
    (multiples of 1/20 and 1/4 on a 4 x 5 grid), absent rows padding each batch to 12: the same statuses,
    cells, ids and elites as `Archive.insert`."""
    tessellation = GRID if kind == "grid" else CVT_16
    archive, mirror, cells = _both(tessellation)
    for batch in sequence:
        k = len(batch)
        fitness = np.array([f for f, _, _ in batch], np.float32)
        descriptors = np.array([[a / 20, b / 20] for _, a, b in batch], np.float32)
        genotypes, candidates = _candidates(np.pad(fitness, (0, 12 - k)), np.pad(descriptors, ((0, 12 - k), (0, 0))),
                                            present=np.arange(12) < k)
        expected = archive.insert(genotypes[:k], fitness, descriptors)
        mirror, got = _insert(mirror, cells, candidates, 0)
        got = jax.tree.map(lambda x, k=k: x[:k], jax.device_get(got))
        np.testing.assert_array_equal(got.status, expected.status)
        np.testing.assert_array_equal(got.cells, np.where(expected.status == Status.INVALID, -1, expected.cells))
        np.testing.assert_array_equal(got.ids, expected.ids)
        _agree(archive, mirror)


def test_grid_cells_are_the_archives_float64_floor_at_every_boundary():
    """0.7 * 10 rounds to 7.0 in float32 where the archive's float64 floor gives 6: the mirror compares with
    each boundary's smallest float32 instead, so every multiple of 1/T lands in the archive's cell."""
    for n in (3, 7, 10, 16, 25):
        grid = Grid([n])
        device = mirrors.DeviceCells.of(grid)
        for steps in (10, 20, 100, 250, 1000):
            d = (np.arange(steps + 1, dtype=np.float32) / np.float32(steps))[:, None]
            got = np.asarray(device.cells(jnp.asarray(d)))
            np.testing.assert_array_equal(got, grid.cells(d), err_msg=f"{n} bins, multiples of 1/{steps}")
    assert np.float32(0.7) * np.float32(10) == 7.0 and Grid([10]).cells(np.float32([[0.7]]))[0] == 6


def test_cvt_cells_are_the_archives():
    cvt = CVT(64, 3, seed=1, samples=5000)
    d = np.random.default_rng(0).integers(0, 101, (20_000, 3)).astype(np.float32) / np.float32(100)
    np.testing.assert_array_equal(np.asarray(mirrors.DeviceCells.of(cvt).cells(jnp.asarray(d))), cvt.cells(d))


def test_absent_candidates_change_nothing():
    archive, mirror, cells = _both(Grid([4]))
    _, candidates = _candidates([1.0, 5.0], [[0.1], [0.9]], present=[False, True])
    mirror, got = _insert(mirror, cells, candidates, 0)
    assert jax.device_get(got.status).tolist() == [Status.NOT_ADDED, Status.NEW]
    assert jax.device_get(mirror.ids).tolist() == [-1, -1, -1, 0]


def test_selection_is_uniform_over_the_filled_cells_and_the_archives_at_the_same_draws():
    archive, mirror, cells = _both(Grid([10]))
    filled = [1, 4, 5, 9]
    genotypes, candidates = _candidates([1.0] * 4, [[(c + 0.5) / 10] for c in filled])
    archive.insert(genotypes, [1.0] * 4, [[(c + 0.5) / 10] for c in filled])
    mirror, _ = _insert(mirror, cells, candidates, 0)
    uniforms = jax.random.uniform(jax.random.PRNGKey(0), (40_000,))
    drawn = np.asarray(jax.jit(mirrors.select_at)(mirror, uniforms))
    assert set(drawn.tolist()) == set(filled)
    counts = np.bincount(drawn, minlength=10)[filled]
    assert np.all(np.abs(counts / 40_000 - 0.25) < 0.01), counts
    # the same draws pick the same cells from the archive (the sync loop's Select) as from the mirror, the
    # boundaries of each rank and the largest float32 below 1 included
    edges = np.asarray([0.0, 0.25, np.nextafter(np.float32(0.25), np.float32(0)), 0.5, 0.75,
                        np.nextafter(np.float32(1), np.float32(0))], np.float32)
    for draws in (np.asarray(uniforms), edges):
        np.testing.assert_array_equal(archive.select_at(draws), np.asarray(mirrors.select_at(mirror, draws)))


def test_metrics_and_merge_and_rows():
    archive, mirror, cells = _both(Grid([4]))
    genotypes, candidates = _candidates([1.0, 3.0], [[0.1], [0.6]])
    archive.insert(genotypes, [1.0, 3.0], [[0.1], [0.6]])
    mirror, _ = _insert(mirror, cells, candidates, 0)
    m = jax.device_get(mirrors.metrics(mirror, 2.0))
    expected = archive.metrics()
    assert (float(m.qd_score), float(m.coverage), int(m.num_elites)) == (expected["qd_score"], expected["coverage"], 2)
    assert (float(m.max_fitness), float(m.mean_fitness)) == (3.0, 2.0)

    # an archive read back: its fitter elites replace the mirror's, the others stay
    other = Archive(Grid([4]), G)
    other.insert(np.ones((2, G), np.float32), [0.5, 4.0], [[0.1], [0.6]])
    rows = other.rows(other.filled_cells, genotypes=True)
    merged = jax.device_get(mirrors.merge(mirror, mirrors.from_rows(rows, 4, G, 1)))
    assert merged.fitness.tolist()[0] == 1.0 and merged.fitness.tolist()[2] == 4.0
    np.testing.assert_array_equal(merged.genotypes[2], np.ones(G))

    back = jax.device_get(mirrors.from_rows(archive.rows(archive.filled_cells, genotypes=True), 4, G, 1))
    _agree(archive, back)
