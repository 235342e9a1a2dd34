"""The sync loop's ledger: each generation's offspring, journaled (length + CRC framed, fsynced) before they are
evaluated and inserted. A resume (or a restarted learner) runs those generations after the last checkpoint
again from their recorded offspring, not from an archive that may already hold them: the same insert (answered
as a duplicate where it had landed) and the same transitions, so the run goes on as if never stopped."""

from __future__ import annotations

import glob
import math
import os

from archive_store.journal import Journal, read_records
from archive_store.serialization import pack, unpack_trusted


class Ledger:
    """Records (dicts with a "generation") in files `ledger-G.log`, G the first record's generation; a new file
    from each checkpoint on, so the files a checkpoint covers can go."""

    def __init__(self, folder: str):
        self.folder = folder
        os.makedirs(folder, exist_ok=True)
        self._journal: Journal | None = None

    def _files(self) -> list[tuple[int, str]]:
        paths = glob.glob(os.path.join(self.folder, "ledger-*.log"))
        return sorted((int(os.path.basename(p)[7:-4]), p) for p in paths)

    def records_from(self, generation: int) -> dict[int, dict]:
        """generation -> its intact record, for those from `generation` on (a torn last record, as a kill leaves
        it, is not one)."""
        records = {}
        for _, path in self._files():
            payloads, _ = read_records(path)
            records.update((r["generation"], r) for r in map(unpack_trusted, payloads) if r["generation"] >= generation)
        return records

    def append(self, record: dict) -> None:
        if self._journal is None:
            self._journal = Journal(os.path.join(self.folder, f"ledger-{record['generation']:012d}.log"))
        self._journal.append(pack(record))

    def rotate(self) -> None:
        """The next record starts a file of its own."""
        if self._journal is not None:
            self._journal.close()
            self._journal = None

    def drop_before(self, generation: int) -> None:
        """Remove the files whose records all are of generations before `generation` (a checkpoint holds them)."""
        files = self._files()
        for (_, path), following in zip(files, [f[0] for f in files[1:]] + [math.inf]):
            if following <= generation and (self._journal is None or path != self._journal.path):
                os.remove(path)

    def close(self) -> None:
        self.rotate()
