"""The archive service under disk faults and hostile clients: real server processes and real gRPC on loopback.

Disk faults are a lowered file-size limit on the server process (`prlimit`, as a full disk or an I/O error
would fail its writes) and bytes appended to a journal; the hostile clients send what a buggy or malicious
client could: long-lived streams, huge selections, odd msgpack, reused request ids.
"""

from __future__ import annotations

import logging
import os
import resource
import signal
import subprocess
import sys
import time
import uuid
import zlib

import grpc
import msgpack
import numpy as np
import psutil
import pytest
from archive_processes import GACQD, TOKEN, start_server

from archive_store.archive import Archive
from archive_store.journal import HEADER
from archive_store.serialization import pack
from archive_store.store import ArchiveStore, RequestIdReused
from archive_store.tessellation import CVT, Tessellation
from services.archive.client import ArchiveClient
from services.archive.server import SERVICE, ArchiveServer
from services.archive.stores import create_store

UNLIMITED = (resource.RLIM_INFINITY, resource.RLIM_INFINITY)


def _batch(rng, info, n=8):
    """n candidates in distinct regions of the descriptor space, fit enough to enter an empty archive."""
    return (rng.normal(size=(n, info["genotype_size"])).astype(np.float32),
            (rng.normal(size=n) + 10).astype(np.float32), rng.uniform(size=(n, 4)).astype(np.float32))


def _everything(client: ArchiveClient) -> dict:
    return client.query(box=([0.0] * 4, [1.0] * 4), genotypes=True)


def _assert_holds_exactly(client: ArchiveClient, batches: list, seq: int | None = None) -> None:
    """The served archive is what inserting `batches` (and nothing else) into an empty one gives, after `seq`
    journaled inserts (default: one per batch)."""
    info = client.info()
    reference = Archive(Tessellation.from_dict(info["tessellation"]), info["genotype_size"], info["qd_offset"])
    for batch in batches:
        reference.insert(*batch)
    served, filled = _everything(client), reference.filled_cells
    np.testing.assert_array_equal(served["cells"], filled)
    np.testing.assert_array_equal(served["fitness"], reference.fitness[filled])
    np.testing.assert_array_equal(served["genotypes"], reference.genotypes[filled])
    assert client.metrics()["seq"] == (len(batches) if seq is None else seq)


def _kill(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)


def _raw(address: str, method: str, body: bytes, timeout: float = 10.0, stream: bool = False):
    channel = grpc.insecure_channel(address, options=[("grpc.max_receive_message_length", 512 * 2**20)])
    metadata = (("authorization", f"Bearer {TOKEN}"),)
    if stream:
        return channel, channel.unary_stream(f"/{SERVICE}/{method}")(body, metadata=metadata)
    try:
        return channel.unary_unary(f"/{SERVICE}/{method}")(body, timeout=timeout, metadata=metadata)
    finally:
        channel.close()


# ---- 1. a failed journal write ---------------------------------------------------------------------------------

@pytest.mark.parametrize("allowance", [0, 64, 100_000], ids=["no byte", "part of the header", "half the record"])
def test_a_failed_journal_write_leaves_the_journal_as_it_was_and_loses_no_later_insert(tmp_path, allowance):
    """A acknowledged; B's write fails after `allowance` bytes (the file-size limit); C acknowledged after the
    limit is lifted; SIGKILL and restart: A and C are there, B is not (its record is 207 kB)."""
    directory = str(tmp_path / "archive")
    journal = os.path.join(directory, "journal.log")
    proc, address = start_server(directory)
    try:
        with ArchiveClient(address, token=TOKEN, retries=0) as client:
            a, b, c = (_batch(np.random.default_rng(i), client.info()) for i in range(3))
            client.insert(*a, request_id="A")
            size = os.path.getsize(journal)
            resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, (size + allowance, resource.RLIM_INFINITY))
            with pytest.raises(grpc.RpcError) as err:
                client.insert(*b, request_id="B")
            assert err.value.code() == grpc.StatusCode.UNAVAILABLE
            assert "the insert was not applied: journal write failed ([Errno 27] File too large)" in err.value.details()
            assert os.path.getsize(journal) == size  # nothing of B stays in the file
            assert client.metrics()["seq"] == 1
            resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, UNLIMITED)
            client.insert(*c, request_id="C")
    finally:
        _kill(proc)
    proc, address = start_server(directory)
    try:
        with ArchiveClient(address, token=TOKEN) as fresh:
            _assert_holds_exactly(fresh, [a, c])
    finally:
        _kill(proc)


def test_journal_write_failures_at_random_points_of_an_insert_stream(tmp_path):
    """20 times a write fails somewhere in a stream of inserts; after SIGKILL and restart every acknowledged
    insert is there and no refused one is."""
    directory = str(tmp_path / "archive")
    journal = os.path.join(directory, "journal.log")
    proc, address = start_server(directory)
    rng = np.random.default_rng(7)
    acked, refused = [], 0
    try:
        with ArchiveClient(address, token=TOKEN, retries=0) as client:
            info = client.info()
            for fault in range(20):
                for _ in range(int(rng.integers(0, 4))):
                    batch = _batch(rng, info, n=int(rng.integers(1, 9)))
                    client.insert(*batch, request_id=uuid.uuid4().hex)
                    acked.append(batch)
                allowance = int(rng.integers(0, 40_000))  # the next record is 26 to 207 kB
                resource.prlimit(proc.pid, resource.RLIMIT_FSIZE,
                                 (os.path.getsize(journal) + allowance, resource.RLIM_INFINITY))
                batch = _batch(rng, info, n=int(rng.integers(1, 9)))
                batch = (batch[0], batch[1] + 100 * (fault + 1), batch[2])  # fitter than all before: it is sent
                try:
                    client.insert(*batch, request_id=uuid.uuid4().hex)
                    acked.append(batch)
                except grpc.RpcError as err:
                    assert err.code() == grpc.StatusCode.UNAVAILABLE, err.details()
                    refused += 1
                resource.prlimit(proc.pid, resource.RLIMIT_FSIZE, UNLIMITED)
    finally:
        _kill(proc)
    assert refused >= 15  # most allowances are smaller than the record
    proc, address = start_server(directory)
    try:
        with ArchiveClient(address, token=TOKEN) as fresh:
            _assert_holds_exactly(fresh, acked)  # each acknowledged request journaled, empty ones too
    finally:
        _kill(proc)


# ---- 2. a zero-filled or undecodable journal tail -----------------------------------------------------------

def _framed(payload: bytes) -> bytes:
    return HEADER.pack(len(payload), zlib.crc32(payload)) + payload


TAILS = {
    "8 zero bytes": b"\0" * 8,
    "4096 zero bytes": b"\0" * 4096,
    "a CRC-valid record that is not msgpack": _framed(b"\xc1\xc1\xc1"),
    "a CRC-valid record that is not an insert": _framed(msgpack.packb({"seq": 3, "x": 1})),
}


@pytest.mark.parametrize("tail", list(TAILS))
def test_a_zero_filled_or_undecodable_journal_tail_is_cut_off_and_kept_aside(tmp_path, tail, caplog):
    directory = str(tmp_path / "archive")
    store = create_store(directory, "ant_uni", CVT(64, 4, seed=0))
    rng = np.random.default_rng(0)
    info = {"genotype_size": store.archive.genotype_size}
    batches = [_batch(rng, info) for _ in range(2)]
    for i, batch in enumerate(batches):
        store.insert(f"r{i}", *batch)
    store.close()
    journal = os.path.join(directory, "journal.log")
    intact = open(journal, "rb").read()
    with open(journal, "ab") as f:
        f.write(TAILS[tail])
    with caplog.at_level(logging.WARNING, logger="gacqd.archive"):
        reopened = ArchiveStore(directory)  # the server's startup: it used to fail with "Unpack failed"
    assert reopened.seq == 2 and reopened.archive.num_elites > 0
    assert open(journal, "rb").read() == intact
    (aside,) = [f for f in os.listdir(directory) if f.startswith("journal.log.torn-")]
    assert open(os.path.join(directory, aside), "rb").read() == TAILS[tail]
    assert f"dropped {len(TAILS[tail])} bytes at offset {len(intact)}" in caplog.text
    reopened.insert("r2", *_batch(rng, info))  # appends follow the intact records
    reopened.close()
    assert ArchiveStore(directory).seq == 3


def test_the_server_starts_on_a_zero_filled_journal_tail(tmp_path):
    directory = str(tmp_path / "archive")
    proc, address = start_server(directory)
    try:
        with ArchiveClient(address, token=TOKEN) as client:
            batch = _batch(np.random.default_rng(0), client.info())
            client.insert(*batch)
    finally:
        _kill(proc)
    with open(os.path.join(directory, "journal.log"), "ab") as f:
        f.write(b"\0" * 4096)
    proc, address = start_server(directory)
    try:
        with ArchiveClient(address, token=TOKEN) as client:
            _assert_holds_exactly(client, [batch])
    finally:
        _kill(proc)


# ---- 3. Watch streams ------------------------------------------------------------------------------------------

@pytest.fixture()
def served(tmp_path):
    store = create_store(str(tmp_path / "archive"), "ant_uni", CVT(64, 4, seed=0))
    server = ArchiveServer(store, token=TOKEN, max_workers=16)
    yield server
    server.stop(grace=1.0)


def _open_stream(address: str):
    channel, call = _raw(address, "Watch", pack({"metrics_every_s": 3600.0}), stream=True)
    next(call)  # the first metrics event: the stream is open
    return channel, call


def test_watch_streams_are_bounded_and_never_starve_the_other_calls(served):
    streams = [_open_stream(served.address) for _ in range(served.service.max_streams)]
    assert served.service.max_streams == 8 and served.service.open_streams == 8
    with pytest.raises(grpc.RpcError) as err:
        _open_stream(served.address)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "8 Watch streams are open" in err.value.details()
    with ArchiveClient(served.address, token=TOKEN, timeout=2.0, retries=0) as client:
        for _ in range(20):  # every other call is served while the streams stay open
            client.metrics()
        start = time.perf_counter()
        for _, call in streams:
            call.cancel()
        while served.service.open_streams:  # a cancelled stream lets its thread go at once
            assert time.perf_counter() - start < 2.0, f"{served.service.open_streams} streams still held"
            time.sleep(0.01)
        last = _open_stream(served.address)
        batch = _batch(np.random.default_rng(0), client.info())
        client.insert(*batch)
        assert msgpack.unpackb(next(last[1]))["event"] == "insert"
        last[1].cancel()
    for channel, _ in streams + [last]:
        channel.close()


def test_sigterm_with_open_watch_streams_exits_within_the_grace_period(tmp_path):
    proc, address = start_server(str(tmp_path / "archive"))
    streams = [_open_stream(address) for _ in range(4)]
    start = time.perf_counter()
    proc.send_signal(signal.SIGTERM)
    try:
        assert proc.wait(timeout=15) == 0  # the grace period is 10 s; the streams end at once
    finally:
        if proc.poll() is None:
            _kill(proc)
    assert time.perf_counter() - start < 5.0
    for channel, call in streams:
        with pytest.raises((grpc.RpcError, StopIteration)):  # ended by the server
            next(call)
        channel.close()


# SIGTERM arrives while the wait loop's main thread holds a lock of `threading`: right as a Condition.wait returns
# inside Event.wait (found by a trace function), where the handler runs at the next bytecode; else after 2 s
SIGTERM_IN_THE_WAIT = """
import os, signal, sys, threading
from services.archive.server import serve_forever

class Stub:
    def stop(self, grace):
        return {"seq": 0, "num_elites": 0}

sent = []

def send():
    if not sent:
        sent.append(True)
        os.kill(os.getpid(), signal.SIGTERM)

def trace(frame, event, arg):
    if event == "return" and frame.f_code is threading.Condition.wait.__code__:
        send()
    return trace

threading.Timer(2.0, send).start()
sys.settrace(trace)
serve_forever(Stub())
sys.settrace(None)
print("stopped", flush=True)
"""


def test_sigterm_in_the_middle_of_the_wait_loop_stops_the_server():
    """The SIGTERM handler takes no lock: it set a threading.Event, whose lock the main thread can hold when the
    signal is handled, and the server hung for good (seen once under load, in test_start)."""
    proc = subprocess.Popen([sys.executable, "-c", SIGTERM_IN_THE_WAIT], stdout=subprocess.PIPE, text=True)
    try:
        out, _ = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        _kill(proc)
        raise AssertionError("serve_forever hung on a SIGTERM handled inside its wait") from None
    assert proc.returncode == 0 and out == "stopped\n"


# ---- 4. to 9. requests that must be refused precisely -------------------------------------------------------

def test_a_select_too_large_for_a_message_is_refused_before_anything_is_built(tmp_path):
    proc, address = start_server(str(tmp_path / "archive"))
    try:
        with ArchiveClient(address, token=TOKEN) as client:
            client.insert(*_batch(np.random.default_rng(0), client.info(), n=1))
        rss = psutil.Process(proc.pid).memory_info().rss
        start = time.perf_counter()
        with pytest.raises(grpc.RpcError) as err:
            _raw(address, "Select", pack({"n": 65536, "genotypes": True}))
        assert time.perf_counter() - start < 2.0
        assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert ("field 'n': 65,536 rows with genotypes of 6,472 float32 are about 1,634 MiB, over the server's "
                "message limit of 256 MiB: ask for at most 10,267 per call") in err.value.details()
        assert psutil.Process(proc.pid).memory_info().rss - rss < 100 * 2**20
        reply = msgpack.unpackb(_raw(address, "Select", pack({"n": 1000, "genotypes": True})))
        assert reply["genotypes"]["shape"] == [1000, 6472]  # within the limit: served
    finally:
        _kill(proc)


def test_a_query_too_large_for_a_message_is_refused(tmp_path):
    store = create_store(str(tmp_path / "archive"), "ant_uni", CVT(64, 4, seed=0))
    server = ArchiveServer(store, token=TOKEN, max_message_bytes=2**20)  # 40 ant genotypes
    try:
        with ArchiveClient(server.address, token=TOKEN, max_message_bytes=2**20) as client:
            rng = np.random.default_rng(0)
            for _ in range(8):
                client.insert(*_batch(rng, client.info(), n=30))
            n = client.metrics()["num_elites"]
            assert n > 40
            with pytest.raises(grpc.RpcError) as err:
                client.query(top=n, genotypes=True)
            assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "field 'limit'" in err.value.details()
            assert len(client.query(top=n)["cells"]) == n  # without genotypes it fits
            assert len(client.query(top=40, genotypes=True)["cells"]) == 40
    finally:
        server.stop(grace=1.0)


MIXED_KEYS = bytes.fromhex("82c4016e01a17802")  # {b"n": 1, "x": 2}


@pytest.mark.parametrize("method", ["Info", "Metrics", "Snapshot", "Watch", "Insert", "Select", "Query"])
def test_a_map_with_bytes_and_string_keys_is_invalid_argument(served, method):
    with pytest.raises(grpc.RpcError) as err:
        if method == "Watch":
            channel, call = _raw(served.address, method, MIXED_KEYS, stream=True)
            try:
                next(call)
            finally:
                channel.close()
        else:
            _raw(served.address, method, MIXED_KEYS)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "field 'request': map keys must be strings, got a bytes key b'n'" in err.value.details()


def _insert_body(n: int, request_id: str, fitness: float = 1.0) -> bytes:
    return pack({"request_id": request_id, "genotypes": np.zeros((n, 6472), np.float32),
                 "fitness": np.full(n, fitness, np.float32), "descriptors": np.full((n, 4), 0.5, np.float32)})


def test_a_request_id_reused_for_another_batch_is_refused(served):
    first = msgpack.unpackb(_raw(served.address, "Insert", _insert_body(64, "gen-1")))
    again = msgpack.unpackb(_raw(served.address, "Insert", _insert_body(64, "gen-1")))  # a retry: the same answer
    assert again["duplicate"] and again["status"] == first["status"] and again["seq"] == first["seq"] == 1
    for other in (_insert_body(5, "gen-1"), _insert_body(64, "gen-1", fitness=2.0)):
        with pytest.raises(grpc.RpcError) as err:
            _raw(served.address, "Insert", other)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "request_id 'gen-1' was already used for another batch" in err.value.details()
    assert served.service.store.seq == 1

    # The reference client names the whole batch, before it leaves out what cannot enter: a fresh client
    # (a resumed run) retrying the same batch is answered as a repeat, another batch under the id refused.
    rng = np.random.default_rng(3)
    with ArchiveClient(served.address, token=TOKEN) as client:
        batch = _batch(rng, client.info(), n=32)
        client.insert(*_batch(rng, client.info(), n=32))  # this client now skips candidates it knows are beaten
        reply = client.insert(*batch, request_id="gen-2")
        assert reply["sent"] < 32
    with ArchiveClient(served.address, token=TOKEN) as resumed:
        repeat = resumed.insert(*batch, request_id="gen-2")  # it sends more rows; the answer is the first one
        assert repeat["sent"] > reply["sent"]
        for key in ("status", "cells", "ids"):
            np.testing.assert_array_equal(repeat[key], reply[key])
        with pytest.raises(RequestIdReused, match="'gen-2' was already used for another batch"):
            resumed.insert(batch[0], batch[1] + 1, batch[2], request_id="gen-2")
    assert served.service.store.seq == 3


def test_select_refuses_a_negative_seed(served):
    _raw(served.address, "Insert", _insert_body(1, "one"))
    with pytest.raises(grpc.RpcError) as err:
        _raw(served.address, "Select", pack({"n": 4, "seed": -1}))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "field 'seed': must be in [0, 9223372036854775807], got -1" in err.value.details()


def test_an_empty_token_is_refused_at_startup(tmp_path):
    result = subprocess.run([GACQD, "archive", "serve", "--task", "ant_uni", "--dir", str(tmp_path / "a"),
                             "--port", "0", "--token", ""], capture_output=True, text=True, timeout=60)
    assert result.returncode != 0 and "--token must not be empty" in result.stderr
    assert not os.path.exists(tmp_path / "a")
    store = create_store(str(tmp_path / "b"), "ant_uni", CVT(64, 4, seed=0))
    with pytest.raises(ValueError, match="token must be a non-empty string"):
        ArchiveServer(store, token="")
    store.close()


def test_an_empty_batch_keeps_its_request_id_and_a_refused_one_leaves_none(tmp_path):
    """An acknowledged request's id answers its retries the same way, an empty batch's too, across a restart
    (it is journaled); a refused request applied nothing and leaves no trace: its id stays free."""
    directory = str(tmp_path / "archive")
    server = ArchiveServer(create_store(directory, "ant_uni", CVT(64, 4, seed=0)), token=TOKEN)
    try:
        empty = msgpack.unpackb(_raw(server.address, "Insert", _insert_body(0, "nothing")))
        assert empty["status"]["shape"] == [0] and empty["seq"] == 1 and not empty["duplicate"]
        with pytest.raises(grpc.RpcError) as err:  # another batch under the empty batch's id
            _raw(server.address, "Insert", _insert_body(3, "nothing"))
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        malformed = pack({"request_id": "refused", "genotypes": np.zeros((3, 6472), np.float32),
                          "fitness": np.ones(3, np.float32), "descriptors": np.full((3, 5), 0.5, np.float32)})
        with pytest.raises(grpc.RpcError) as err:
            _raw(server.address, "Insert", malformed)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        accepted = msgpack.unpackb(_raw(server.address, "Insert", _insert_body(3, "refused")))
        assert not accepted["duplicate"] and accepted["seq"] == 2
    finally:
        server.stop(grace=1.0)
    server = ArchiveServer(ArchiveStore(directory), token=TOKEN)  # restarted on its directory
    try:
        again = msgpack.unpackb(_raw(server.address, "Insert", _insert_body(0, "nothing")))
        assert again["duplicate"] and again["status"]["shape"] == [0] and again["seq"] == 2
        with pytest.raises(grpc.RpcError) as err:
            _raw(server.address, "Insert", _insert_body(3, "nothing"))
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    finally:
        server.stop(grace=1.0)


def test_an_unforeseen_server_error_is_internal_not_unknown(served):
    """A snapshot that cannot be written (its temp file's name is taken by a directory)."""
    taken = os.path.join(served.service.store.directory, "snapshot.msgpack.tmp")
    os.mkdir(taken)
    with pytest.raises(grpc.RpcError) as err:
        _raw(served.address, "Snapshot", pack({}))
    assert err.value.code() == grpc.StatusCode.INTERNAL
    assert "Snapshot failed: IsADirectoryError" in err.value.details()
    assert msgpack.unpackb(_raw(served.address, "Metrics", pack({})))["seq"] == 0  # still serving
    os.rmdir(taken)
