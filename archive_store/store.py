"""A durable archive in a directory: metadata, the last snapshot and the journal of inserts since.

Every accepted insert is journaled (fsync) before `insert` returns; an insert whose journal write fails
is refused and leaves nothing behind (`JournalWriteError`; see `archive_store.journal`). Recovery is the
last snapshot plus a replay of the journal, stopping at the first torn, corrupt or undecodable record
(it is set aside, not lost). Inserts carry a request id and a digest of their batch: a retried insert is
applied once, and an id reused for another batch is refused (`RequestIdReused`); the ids of recent
requests survive snapshots and restarts; an empty batch's too (it is journaled like any other, so a later
batch under its id is refused and its retry gets its answer). A refused insert leaves no trace: its id stays
free.
"""

from __future__ import annotations

import collections
import os
import threading
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from archive_store.archive import Archive, InsertResult, batch_digest, result_of
from archive_store.journal import Journal, JournalWriteError, atomic_write, read_records
from archive_store.serialization import pack, unpack_trusted
from archive_store.tessellation import Tessellation

RECENT_REQUESTS = 10_000
__all__ = ["ArchiveStore", "JournalWriteError", "RequestIdReused", "read_store", "replay"]


class RequestIdReused(ValueError):
    """A request id already answered for another batch."""

    def __init__(self, request_id: str):
        super().__init__(f"request_id {request_id!r} was already used for another batch: a retry must send the "
                         "same batch, and a new batch needs a new id")
        self.request_id = request_id


class ArchiveStore:
    """An `Archive` whose inserts are journaled and whose state is snapshotted in `directory`."""

    META, SNAPSHOT, JOURNAL = "archive.meta", "snapshot.msgpack", "journal.log"

    def __init__(self, directory: str):
        """Open the store in `directory` (created with `ArchiveStore.create`), recovering its state."""
        self.directory = directory
        meta = _read_meta(directory)
        self.info: dict = meta["info"]
        self.archive = _empty_archive(meta)
        self.lock = threading.RLock()
        # request id -> (its answer, the digest of its batch; None for requests recorded before digests)
        self.recent: collections.OrderedDict[str, tuple[InsertResult, str | None]] = collections.OrderedDict()
        snap = _restore_snapshot(directory, self.archive)
        self.seq = self.snapshot_seq = snap["seq"] if snap else 0  # inserts applied so far; in the snapshot
        for rid, status, cells, ids, *later in (snap or {}).get("recent", []):  # later: digest, index, metrics
            digest, index, metrics = (later + [None] * 3)[:3]
            self.recent[rid] = (InsertResult(status, cells, ids, index, metrics), digest)
        self.journal = Journal(os.path.join(directory, self.JOURNAL))
        replayed = replay(self.archive, self.seq, [payload for _, payload in self.journal.recovered], self._apply)
        self.replayed = replayed.applied
        if replayed.stopped is not None:
            self.journal.cut(self.journal.recovered[replayed.stopped][0], replayed.why)

    @classmethod
    def create(cls, directory: str, tessellation: Tessellation, genotype_size: int, qd_offset: float = 0.0,
               info: dict | None = None) -> ArchiveStore:
        """Create an empty store in `directory` (which must not hold one) and open it."""
        os.makedirs(directory, exist_ok=True)
        meta_path = os.path.join(directory, cls.META)
        if os.path.exists(meta_path):
            raise FileExistsError(f"{directory} already holds an archive")
        atomic_write(meta_path, pack({"tessellation": tessellation.to_dict(), "genotype_size": int(genotype_size),
                                      "qd_offset": float(qd_offset), "info": info or {}, "created": time.time()}))
        return cls(directory)

    @staticmethod
    def exists(directory: str) -> bool:
        return os.path.exists(os.path.join(directory, ArchiveStore.META))

    @staticmethod
    def read_info(directory: str) -> dict:
        """The info of the archive in `directory`, read from its metadata alone (no journal replayed)."""
        return _read_meta(directory)["info"]

    def _apply(self, record: dict) -> InsertResult:
        self.archive.apply(record["effect"])
        result = result_of(np.asarray(record["status"]), np.asarray(record["cells"]), record["effect"])
        result.index, result.metrics = record.get("batch_index"), self.archive.metrics()
        self.seq = record["seq"]
        self._remember(record["request_id"], result, record.get("digest"))
        return result

    def _remember(self, request_id: str, result: InsertResult, digest: str | None) -> None:
        self.recent[request_id] = (result, digest)
        while len(self.recent) > RECENT_REQUESTS:
            self.recent.popitem(last=False)

    def insert(self, request_id: str, genotypes, fitness, descriptors, origin="ga", generation: int = 0,
               parents=None, eval_key=None, eval_slot=None, digest: str | None = None,
               batch_index=None) -> tuple[InsertResult, bool]:
        """Insert a batch once per `request_id`; returns (result, whether it was a repeat). `origin`: one for
        the batch or one per candidate; the per-candidate fields as in `Archive.effect`. `digest` names the
        batch (default: `batch_digest` of what is given); an id seen with another digest raises
        `RequestIdReused`. `batch_index`: where the inserter sent only some of its batch, their positions
        in it (kept with the answer, so a repeat can be mapped back). A failed journal write raises
        `JournalWriteError` and applies nothing."""
        with self.lock:
            fitness = np.asarray(fitness, np.float32)
            descriptors = np.asarray(descriptors, np.float32)
            digest = digest or batch_digest(genotypes, fitness, descriptors, origin, generation, parents, eval_key,
                                            eval_slot)
            if request_id in self.recent:
                result, seen = self.recent[request_id]
                if seen is not None and seen != digest:
                    raise RequestIdReused(request_id)
                return result, True
            self.archive.check_batch(genotypes, fitness, descriptors)
            status, cells = self.archive.plan(fitness, descriptors)
            effect = self.archive.effect(status, cells, genotypes, fitness, descriptors, origin, generation, parents,
                                         eval_key, eval_slot)
            record = {"seq": self.seq + 1, "request_id": request_id, "status": status, "cells": cells,
                      "effect": effect, "digest": digest}
            if batch_index is not None:
                record["batch_index"] = np.asarray(batch_index, np.int64)
            self.journal.append(pack(record))  # durable before it is applied or acknowledged
            return self._apply(record), False

    def snapshot(self) -> dict:
        """Write the whole state atomically, then empty the journal. Returns what was written."""
        with self.lock:
            recent = [[rid, r.status, r.cells, r.ids, digest, r.index, r.metrics]
                      for rid, (r, digest) in self.recent.items()]
            data = pack({"seq": self.seq, "state": self.archive.state(), "recent": recent, "time": time.time()})
            atomic_write(os.path.join(self.directory, self.SNAPSHOT), data)
            self.journal.reset()
            self.snapshot_seq = self.seq
            return {"seq": self.seq, "bytes": len(data), "num_elites": self.archive.num_elites}

    def close(self) -> None:
        self.journal.close()


def check_record(record, archive: Archive) -> dict:
    """`record` if it is a whole insert record for `archive`, else a ValueError saying what is wrong."""
    if not isinstance(record, dict) or not {"seq", "request_id", "status", "cells", "effect"} <= set(record):
        raise ValueError("not a map with seq, request_id, status, cells and effect")
    if not isinstance(record["seq"], int) or isinstance(record["seq"], bool):
        raise ValueError(f"seq must be an integer, got {record['seq']!r:.40}")
    if not isinstance(record["effect"], dict):
        raise ValueError("effect is not a map")
    effect, n = record["effect"], len(record["effect"].get("cells", []))
    expected = {"ids": (n,), "fitness": (n,), "genotypes": (n, archive.genotype_size),
                "descriptors": (n, archive.tessellation.descriptor_size)}
    for name, shape in expected.items():
        if np.shape(effect.get(name)) != shape:
            raise ValueError(f"effect {name} has shape {list(np.shape(effect.get(name)))}, not {list(shape)}")
    if np.shape(record["status"]) != np.shape(record["cells"]):
        raise ValueError("status and cells differ in length")
    return record


class Replayed(NamedTuple):
    """What `replay` did: the seq reached, the records applied, and where it stopped (None: at the end)."""

    seq: int
    applied: int
    stopped: int | None = None  # the index of the record the intact journal ends before
    why: str | None = None
    gap: bool = False  # it stopped at a record that does not follow on (a seq skipped): a compacted journal


def replay(archive: Archive, seq: int, payloads: Sequence[bytes],
           apply: Callable[[dict], object] | None = None) -> Replayed:
    """Replay journal records onto `archive`, which holds the inserts up to `seq` (its snapshot's), the one way
    both an `ArchiveStore` recovering and `read_store` read a journal: records at or below `seq` are in the
    snapshot already and passed over; each later one must be a whole insert record for the archive
    (`check_record`) and the next seq, and is given to `apply` (default: the archive applies its effect).
    The first that is neither ends the intact journal: the store cuts it off there, `read_store` reads up to it (or,
    for a seq skipped, reads again: a server compacted the journal meanwhile)."""
    apply = apply or (lambda record: archive.apply(record["effect"]))
    applied = 0
    for i, payload in enumerate(payloads):
        try:
            record = check_record(unpack_trusted(payload), archive)
        except Exception as err:  # noqa: BLE001 - whatever does not decode ends the intact journal
            return Replayed(seq, applied, i, f"record {i} passes its CRC but is not an insert record "
                                             f"({type(err).__name__}: {err})")
        if record["seq"] <= seq:
            continue  # already in the snapshot (a crash between snapshot and journal reset)
        if record["seq"] != seq + 1:
            return Replayed(seq, applied, i, f"record {i} has seq {record['seq']} where {seq + 1} follows (inserts "
                                             "are missing before it)", gap=True)
        apply(record)
        seq, applied = record["seq"], applied + 1
    return Replayed(seq, applied)


def _read_meta(directory: str) -> dict:
    path = os.path.join(directory, ArchiveStore.META)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no archive in {directory} (missing {ArchiveStore.META}); create one first")
    with open(path, "rb") as f:
        return unpack_trusted(f.read())


def _empty_archive(meta: dict) -> Archive:
    return Archive(Tessellation.from_dict(meta["tessellation"]), meta["genotype_size"], meta["qd_offset"])


def _restore_snapshot(directory: str, archive: Archive) -> dict | None:
    """Load the store's snapshot (if any) into the empty `archive`; returns the snapshot."""
    path = os.path.join(directory, ArchiveStore.SNAPSHOT)
    if not os.path.exists(path):
        return None
    with open(path, "rb") as f:
        snap = unpack_trusted(f.read())
    archive.restore(snap["state"])
    return snap


def read_store(directory: str, attempts: int = 5) -> tuple[Archive, dict, int]:
    """(archive, info, seq) of the store in `directory`, without writing: the snapshot and the journal's
    intact records.

    Opening an `ArchiveStore` would open the journal for appending and cut a torn tail off it, which must not
    happen while a server is appending. If a server snapshots (and empties its journal) between the two
    reads, the journal's records no longer follow the snapshot read; then it reads again, `attempts` times.
    """
    meta = _read_meta(directory)
    for _ in range(attempts):
        archive = _empty_archive(meta)
        snap = _restore_snapshot(directory, archive)
        seq = int(snap["seq"]) if snap else 0
        records, _ = read_records(os.path.join(directory, ArchiveStore.JOURNAL))
        replayed = replay(archive, seq, records)
        if not replayed.gap:  # (a gap: the journal was compacted after the snapshot was read)
            return archive, meta["info"], replayed.seq
    raise RuntimeError(f"the archive in {directory} kept changing while it was read ({attempts} attempts); try again")
