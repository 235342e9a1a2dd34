"""An append-only journal of records framed by length and CRC-32, fsynced before an append returns."""

from __future__ import annotations

import os
import struct
import zlib

HEADER = struct.Struct("<II")  # payload length, CRC-32 of the payload
MAX_RECORD = 1 << 31


def fsync_directory(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(path: str, data: bytes) -> None:
    """Write to a temp file, fsync it, rename it over `path`, fsync the directory."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_directory(os.path.dirname(os.path.abspath(path)))


def read_records(path: str) -> tuple[list[bytes], int]:
    """The intact records of a journal and the byte length they span.

    Reading stops at the first torn or corrupt record (a crash mid-append leaves at most one, at the end).
    """
    records, offset = [], 0
    if not os.path.exists(path):
        return records, 0
    with open(path, "rb") as f:
        data = f.read()
    while offset + HEADER.size <= len(data):
        length, crc = HEADER.unpack_from(data, offset)
        start, end = offset + HEADER.size, offset + HEADER.size + length
        if end > len(data) or zlib.crc32(data[start:end]) != crc:
            break
        records.append(data[start:end])
        offset = end
    return records, offset


class Journal:
    """Appends records to `path`; opening it drops a torn tail so new records follow intact ones."""

    def __init__(self, path: str):
        self.path = path
        self.recovered, valid = read_records(path)
        with open(path, "ab") as f:
            f.truncate(valid)
        self._file = open(path, "ab")

    def append(self, payload: bytes) -> None:
        if len(payload) >= MAX_RECORD:
            raise ValueError(f"journal record of {len(payload)} bytes exceeds {MAX_RECORD}")
        self._file.write(HEADER.pack(len(payload), zlib.crc32(payload)) + payload)
        self._file.flush()
        os.fsync(self._file.fileno())

    def reset(self) -> None:
        """Empty the journal (after a snapshot holds everything it had)."""
        self._file.close()
        atomic_write(self.path, b"")
        self._file = open(self.path, "ab")
        self.recovered = []

    def close(self) -> None:
        self._file.close()
