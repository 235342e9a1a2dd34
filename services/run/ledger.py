"""The run's outbox: what a generation reported, journaled (length + CRC framed, fsynced) before the archive
service sees it, so a resume after kill -9 sends every reported generation's elites again (the service answers a
request id it has applied from its memory) and none is lost or applied twice."""

from __future__ import annotations

import glob
import math
import os

from archive_store.journal import Journal, read_records
from archive_store.serialization import pack, unpack_trusted


class Ledger:
    """Records in files `ledger-SEQ.log` (SEQ the first record's), a new file from each checkpoint on, so the
    files a checkpoint covers can go."""

    def __init__(self, folder: str):
        self.folder = folder
        os.makedirs(folder, exist_ok=True)
        self.seq = max((r["seq"] for r in self.records_after(-1)), default=0)
        self._journal: Journal | None = None

    def _files(self) -> list[tuple[int, str]]:
        paths = glob.glob(os.path.join(self.folder, "ledger-*.log"))
        return sorted((int(os.path.basename(p)[7:-4]), p) for p in paths)

    def records_after(self, seq: int) -> list[dict]:
        """The intact records after `seq`, in order (a torn last record, as a kill leaves it, is not one)."""
        records = []
        for _, path in self._files():
            payloads, _ = read_records(path)
            records += [r for r in map(unpack_trusted, payloads) if r["seq"] > seq]
        return records

    def append(self, record: dict) -> None:
        if self._journal is None:
            self._journal = Journal(os.path.join(self.folder, f"ledger-{self.seq + 1:012d}.log"))
        self.seq += 1
        self._journal.append(pack({**record, "seq": self.seq}))

    def rotate(self) -> None:
        """The next record starts a file of its own."""
        if self._journal is not None:
            self._journal.close()
            self._journal = None

    def drop_through(self, seq: int) -> None:
        """Remove the files whose records all are at or before `seq` (a checkpoint covers them)."""
        files = self._files()
        for (_, path), following in zip(files, [f[0] for f in files[1:]] + [math.inf]):
            if following - 1 <= seq and (self._journal is None or path != self._journal.path):
                os.remove(path)

    def close(self) -> None:
        self.rotate()
