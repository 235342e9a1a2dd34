"""archive_store: insertion against a loop-based reference, tessellations, selection, metrics, durability."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from archive_store import tessellation
from archive_store.archive import Archive, Status
from archive_store.journal import Journal, read_records
from archive_store.store import ArchiveStore, RequestIdReused
from archive_store.tessellation import CVT, Grid, parse_tessellation

G = 3  # genotype size of the small archives here


def reference_insert(occupant_fitness: dict, batch_cells, batch_fitness) -> list[Status]:
    """One candidate at a time: per cell, the batch's fittest (first on ties) must beat the occupant."""
    status = []
    best_in_batch = {}
    for i, (c, f) in enumerate(zip(batch_cells, batch_fitness)):
        if c is None:
            continue
        if c not in best_in_batch or f > batch_fitness[best_in_batch[c]]:
            best_in_batch[c] = i
    for i, (c, f) in enumerate(zip(batch_cells, batch_fitness)):
        if c is None:
            status.append(Status.INVALID)
        elif best_in_batch[c] == i and f > occupant_fitness.get(c, -np.inf):
            status.append(Status.IMPROVED if c in occupant_fitness else Status.NEW)
        else:
            status.append(Status.NOT_ADDED)
    for c, i in best_in_batch.items():
        if status[i] in (Status.NEW, Status.IMPROVED):
            occupant_fitness[c] = batch_fitness[i]
    return status


values = st.one_of(st.floats(-3, 3, width=32), st.sampled_from([0.0, 1.0, 1.0, float("nan"), float("inf")]))
descriptor = st.lists(st.one_of(st.floats(-0.5, 1.5, width=32), st.just(float("nan"))), min_size=2, max_size=2)
batch = st.lists(st.tuples(values, descriptor), min_size=1, max_size=12)


@settings(max_examples=150, deadline=None)
@given(st.lists(batch, min_size=1, max_size=5))
def test_insert_matches_the_loop_reference(batches):
    grid = Grid([3, 3])
    archive = Archive(grid, G)
    occupants: dict = {}
    for b in batches:
        fitness = np.array([f for f, _ in b], np.float32)
        descriptors = np.array([d for _, d in b], np.float32)
        genotypes = np.arange(len(b) * G, dtype=np.float32).reshape(len(b), G)
        valid = np.isfinite(fitness) & np.isfinite(descriptors).all(1)
        cells = [int(grid.cells(descriptors[i:i + 1])[0]) if valid[i] else None for i in range(len(b))]
        expected = reference_insert(occupants, cells, fitness)
        result = archive.insert(genotypes, fitness, descriptors)
        assert [Status(s) for s in result.status] == expected
        added = result.status <= Status.IMPROVED
        np.testing.assert_array_equal(archive.genotypes[result.cells[added]], genotypes[added])
        assert (result.ids[added] >= 0).all() and (result.ids[~added] == -1).all()
    assert {int(c): float(archive.fitness[c]) for c in archive.filled_cells} == pytest.approx(occupants)
    assert archive.num_elites == len(occupants)


def test_descriptors_outside_the_bounds_are_clipped():
    archive = Archive(Grid([4, 4]), G)
    result = archive.insert(np.zeros((2, G), np.float32), [1.0, 2.0], [[-1.0, 0.5], [2.0, 9.0]])
    assert list(result.cells) == [Grid([4, 4]).cells(np.array([[0.0, 0.5]]))[0], 15]
    np.testing.assert_array_equal(archive.descriptors[result.cells], [[0.0, 0.5], [1.0, 1.0]])


def test_grid_cells_by_arithmetic_and_cvt_cells_by_brute_force():
    rng = np.random.default_rng(0)
    grid = Grid([10, 5, 2, 3], low=[0, -1, 0, 0], high=[1, 1, 2, 3])
    x = rng.uniform([0, -1, 0, 0], [1, 1, 2, 3], (1000, 4)).astype(np.float32)
    bins = np.floor((x - grid.low) / (grid.high - grid.low) * grid.cells_per_dim).astype(int)
    expected = ((bins[:, 0] * 5 + bins[:, 1]) * 2 + bins[:, 2]) * 3 + bins[:, 3]
    np.testing.assert_array_equal(grid.cells(x), expected)
    np.testing.assert_array_equal(grid.cells(grid.centroids), np.arange(grid.num_cells))

    cvt = CVT.from_centroids(rng.uniform(0, 1, (10_000, 4)), 0.0, 1.0, seed=1)
    queries = rng.uniform(0, 1, (20_000, 4)).astype(np.float32)
    start = time.perf_counter()
    cells = cvt.cells(queries)
    assert time.perf_counter() - start < 1.0, "nearest-cell lookup must stay fast at 10,000 cells"
    d2 = ((queries[:500, None, :] - cvt.centroids[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(cells[:500], d2.argmin(1))


def test_cvt_is_a_converged_kmeans_deterministic_for_a_seed_with_its_quality_recorded(monkeypatch):
    monkeypatch.delenv(tessellation.CVT_CACHE_ENV, raising=False)  # each computed, none loaded
    cvt = CVT(128, 2, seed=1, samples=20_000)
    again, other = CVT(128, 2, seed=1, samples=20_000), CVT(128, 2, seed=2, samples=20_000)
    np.testing.assert_array_equal(again.centroids, cvt.centroids)  # seeded: computed once, reproducible
    assert not np.array_equal(other.centroids, cvt.centroids)
    points = np.random.default_rng(1).uniform(0, 1, (20_000, 2))  # the samples the CVT was fitted to
    mean_distance = np.mean(np.min(np.linalg.norm(points[:, None] - cvt.centroids[None], axis=-1), axis=1))
    assert cvt.quality["mean_distance"] == pytest.approx(mean_distance, rel=1e-5)
    assert cvt.quality["samples"] == 20_000 and 1 < cvt.quality["iterations"] < 300  # stopped by convergence
    # Lloyd's fixed point: every centroid is the mean of the samples nearest to it
    nearest = cvt.cells(points.astype(np.float32))
    means = np.stack([points[nearest == c].mean(axis=0) for c in range(128)])
    np.testing.assert_allclose(means, cvt.centroids, atol=2e-3)
    # and far better than the samples it could have started from: a regular quantizer of 128 cells in the
    # unit square has a mean distance of 0.377 / sqrt(128) = 0.033; random centroids do 40% worse
    assert cvt.quality["mean_distance"] < 0.034
    restored = CVT.from_centroids(cvt.centroids, 0.0, 1.0, seed=1, quality=cvt.quality)
    assert restored.to_dict()["quality"] == cvt.quality


def test_a_cvt_is_computed_once_per_cache_folder_and_a_torn_file_again(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv(tessellation.CVT_CACHE_ENV, str(tmp_path))
    computed = []
    kmeans = tessellation._kmeans
    monkeypatch.setattr(tessellation, "_kmeans", lambda *args: computed.append(args) or kmeans(*args))
    first = CVT(32, 4, seed=3)
    (path,) = tmp_path.iterdir()
    again = CVT(32, 4, seed=3)  # loaded: the same centroids and quality
    assert len(computed) == 1
    np.testing.assert_array_equal(again.centroids, first.centroids)
    assert again.quality == first.quality and again.to_dict()["seed"] == 3
    others = CVT(32, 4, seed=4), CVT(32, 4, seed=3, high=2.0), CVT(32, 3, seed=3), CVT(32, 4, seed=3, samples=900)
    for other in others:
        assert not np.array_equal(other.centroids[:, :3], first.centroids[:, :3])  # each its own file
    assert len(computed) == 5 and len(list(tmp_path.iterdir())) == 5
    path.write_bytes(path.read_bytes()[:50])  # torn
    with caplog.at_level("WARNING", logger=tessellation.__name__):
        torn = CVT(32, 4, seed=3)
    assert "unreadable" in caplog.text and len(computed) == 6
    np.testing.assert_array_equal(torn.centroids, first.centroids)
    np.testing.assert_array_equal(CVT(32, 4, seed=3).centroids, first.centroids)  # rewritten whole
    assert len(computed) == 6
    np.savez(path, centroids=first.centroids[:16], quality="{}")  # readable, but not these cells
    np.testing.assert_array_equal(CVT(32, 4, seed=3).centroids, first.centroids)
    assert len(computed) == 7 and "expected float32 [32, 4]" in caplog.text


def test_parse_tessellation_messages():
    assert parse_tessellation("10x10x10x10", None, 4).num_cells == 10_000
    assert parse_tessellation("5", None, 2).num_cells == 25
    with pytest.raises(ValueError, match="3 dimensions, the descriptor has 4"):
        parse_tessellation("3x3x3", None, 4)
    with pytest.raises(ValueError, match="exactly one"):
        parse_tessellation("3x3", 64, 2)
    with pytest.raises(ValueError, match="high > low"):
        Grid([2, 2], low=1.0, high=0.0)


def test_metrics_selection_and_table():
    archive = Archive(Grid([2, 2]), G, qd_offset=10.0)
    with pytest.raises(LookupError, match="empty"):
        archive.select(1, np.random.default_rng(0))
    archive.insert(np.ones((3, G), np.float32), [1.0, -2.0, 4.0], [[0.1, 0.1], [0.9, 0.1], [0.9, 0.9]],
                   origin="pg", generation=7, parents=[[1, -1], [2, 3], [-1, -1]])
    m = archive.metrics()
    assert m["qd_score"] == pytest.approx(1.0 - 2.0 + 4.0 + 3 * 10.0)
    assert m["coverage"] == 75.0 and m["num_elites"] == 3
    assert m["max_fitness"] == 4.0 and m["mean_fitness"] == pytest.approx(1.0)
    picks = archive.select(3000, np.random.default_rng(1))
    counts = np.bincount(picks, minlength=4)
    assert counts[archive.filled_cells].min() > 900 and counts[1] == 0  # uniform over filled cells only
    np.testing.assert_array_equal(picks, archive.select(3000, np.random.default_rng(1)))
    table = archive.to_table()
    assert [r["fitness"] for r in table] == [1.0, -2.0, 4.0]
    assert table[1]["origin"] == "pg" and table[1]["generation"] == 7
    assert (table[1]["parent_0"], table[1]["parent_1"]) == (2, 3) and set(table[0]) >= {"d0", "d1", "cell"}


# ---- durability ------------------------------------------------------------------------------


def _batch(rng, n=16, shift=0.0):
    return (rng.normal(size=(n, G)).astype(np.float32), (rng.normal(size=n) + shift).astype(np.float32),
            rng.uniform(size=(n, 2)).astype(np.float32))


def _same_state(a: Archive, b: Archive) -> None:
    for field in Archive.STATE_FIELDS:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert a.next_id == b.next_id


def test_the_archive_plot_panels_labels_stay_clear_of_each_other():
    """ant_uni's 4 descriptors, 6 panels: each inner panel's y-label ran into the panel on its left."""
    from services.archive.plot import archive_figure

    rng = np.random.default_rng(0)
    fig = archive_figure(rng.uniform(size=(50, 4)), rng.normal(size=50), [0.0] * 4, [1.0] * 4, "ant_uni")
    renderer = fig.canvas.get_renderer()
    fig.draw(renderer)
    panels = [ax for ax in fig.axes if ax.get_label() != "<colorbar>" and ax.axison]
    assert len(panels) == 6
    boxes = [ax.get_tightbbox(renderer) for ax in panels]  # each panel with its ticks and labels
    for a in range(len(boxes)):
        for b in range(a + 1, len(boxes)):
            assert not boxes[a].overlaps(boxes[b]), (panels[a].get_ylabel(), panels[b].get_ylabel())


def test_journal_drops_a_torn_tail_and_a_corrupt_record(tmp_path):
    path = str(tmp_path / "j.log")
    journal = Journal(path)
    for i in range(5):
        journal.append(f"record {i}".encode())
    journal.close()
    size = os.path.getsize(path)
    with open(path, "r+b") as f:
        f.truncate(size - 3)  # a crash in the middle of the last append
    records, valid = read_records(path)
    assert records == [f"record {i}".encode() for i in range(4)]
    journal = Journal(path)  # drops the torn tail so new records follow intact ones
    assert os.path.getsize(path) == valid
    journal.append(b"after")
    journal.close()
    assert read_records(path)[0][-1] == b"after"
    with open(path, "r+b") as f:
        f.seek(8 + 3)  # inside the first record's payload
        f.write(b"X")
    assert read_records(path)[0] == []


def test_store_recovers_from_snapshot_and_journal(tmp_path):
    rng = np.random.default_rng(0)
    store = ArchiveStore.create(str(tmp_path), Grid([4, 4]), G, qd_offset=1.0, info={"task": "test"})
    reference = Archive(Grid([4, 4]), G, qd_offset=1.0)
    batches = []
    for i in range(6):
        batch = _batch(rng, shift=i * 0.3)
        batches.append(batch)
        result, duplicate = store.insert(f"req-{i}", *batch, origin="ga", generation=i)
        assert not duplicate
        expected = reference.insert(*batch, generation=i)
        np.testing.assert_array_equal(result.status, expected.status)
        if i == 2:
            assert store.snapshot()["seq"] == 3
            assert os.path.getsize(tmp_path / ArchiveStore.JOURNAL) == 0  # compacted
    store.close()
    reopened = ArchiveStore(str(tmp_path))
    assert reopened.seq == 6 and reopened.replayed == 3 and reopened.info == {"task": "test"}
    for field in ("genotypes", "fitness", "descriptors", "ids", "generation", "origin", "parents"):
        np.testing.assert_array_equal(getattr(reopened.archive, field), getattr(reference, field))
    # A retried request is applied once, also across restarts (from the journal and from the snapshot), and
    # its id, with its batch's digest, cannot be taken by another batch.
    for i in (4, 1):
        again, duplicate = reopened.insert(f"req-{i}", *batches[i], origin="ga", generation=i)
        assert duplicate and reopened.seq == 6
        with pytest.raises(RequestIdReused, match=f"'req-{i}' was already used for another batch"):
            reopened.insert(f"req-{i}", *_batch(rng, shift=10.0), origin="ga", generation=i)
    reopened.close()


def test_crash_between_snapshot_and_journal_reset_replays_nothing_twice(tmp_path):
    rng = np.random.default_rng(1)
    store = ArchiveStore.create(str(tmp_path), Grid([4, 4]), G)
    for i in range(3):
        store.insert(f"r{i}", *_batch(rng))
    journal = (tmp_path / ArchiveStore.JOURNAL).read_bytes()
    store.snapshot()
    store.close()
    (tmp_path / ArchiveStore.JOURNAL).write_bytes(journal)  # as if the reset had not happened
    reopened = ArchiveStore(str(tmp_path))
    assert reopened.replayed == 0 and reopened.seq == 3
    _same_state(reopened.archive, store.archive)


def test_read_store_and_the_store_replay_a_journal_alike(tmp_path):
    """A record that passes its CRC but is no insert record for the archive (an effect of another genotype
    size) ends the intact journal for `read_store` as for a recovering `ArchiveStore`: both stop before it."""
    from archive_store.serialization import pack
    from archive_store.store import read_store

    rng = np.random.default_rng(2)
    store = ArchiveStore.create(str(tmp_path), Grid([4, 4]), G)
    store.insert("r0", *_batch(rng))
    good = store.archive.num_elites
    genotypes, fitness, descriptors = _batch(rng, shift=5.0)
    status, cells = store.archive.plan(fitness, descriptors)
    effect = store.archive.effect(status, cells, genotypes, fitness, descriptors)
    effect["genotypes"] = np.zeros((len(effect["cells"]), G + 1), np.float32)  # a record of another archive
    store.journal.append(pack({"seq": 2, "request_id": "r1", "status": status, "cells": cells, "effect": effect}))
    store.close()
    archive, _, seq = read_store(str(tmp_path))  # read first: opening the store cuts the record off
    reopened = ArchiveStore(str(tmp_path))
    assert (seq, archive.num_elites) == (reopened.seq, reopened.archive.num_elites) == (1, good)
    _same_state(archive, reopened.archive)
    reopened.close()


def test_a_rejected_insert_changes_nothing(tmp_path):
    store = ArchiveStore.create(str(tmp_path), Grid([4, 4]), G)
    with pytest.raises(ValueError, match="genotypes must have shape \\[2, 3\\]"):
        store.insert("bad", np.zeros((2, 4), np.float32), [1.0, 2.0], [[0.1, 0.1], [0.2, 0.2]])
    with pytest.raises(ValueError, match="origin must be one of"):
        store.insert("bad2", np.zeros((1, G), np.float32), [1.0], [[0.1, 0.1]], origin="mutation")
    assert store.seq == 0 and store.archive.num_elites == 0
    assert os.path.getsize(tmp_path / ArchiveStore.JOURNAL) == 0


def test_serialization_keeps_every_shape_and_dtype():
    from archive_store.serialization import pack, unpack_trusted

    arrays = [np.full((), 1.5, np.float32), np.zeros((0, 3), np.int64), np.arange(6, dtype=np.uint8).reshape(2, 3),
              np.asfortranarray(np.arange(6.0).reshape(2, 3)), np.array(7, np.int32)]
    for a, b in zip(arrays, unpack_trusted(pack(arrays))):
        assert (b.shape, b.dtype) == (a.shape, a.dtype) and np.array_equal(a, b)
