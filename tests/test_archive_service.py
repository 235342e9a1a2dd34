"""The archive service over real gRPC on loopback: methods, bad input, fuzzing, auth, TLS, crash recovery."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import threading
import time
import uuid

import grpc
import msgpack
import numpy as np
import pytest
from archive_processes import GACQD, TOKEN, start_server
from PIL import Image

from archive_store.archive import Archive, Status
from archive_store.serialization import pack, unpack_trusted
from archive_store.tessellation import CVT, Tessellation
from services.archive.client import ArchiveClient
from services.archive.server import SERVICE, ArchiveServer
from services.archive.stores import create_store

CELLS = 64


@pytest.fixture(scope="module")
def tessellation():
    return CVT(CELLS, 4, seed=0)


@pytest.fixture()
def server(tmp_path, tessellation):
    store = create_store(str(tmp_path / "archive"), "ant_uni", tessellation)
    srv = ArchiveServer(store, token=TOKEN, max_message_bytes=8 * 2**20)
    yield srv
    srv.stop(grace=1.0)


@pytest.fixture()
def client(server):
    with ArchiveClient(server.address, token=TOKEN, timeout=10.0) as c:
        yield c


def _batch(rng, info, n=32, shift=0.0):
    return (rng.normal(size=(n, info["genotype_size"])).astype(np.float32),
            (rng.normal(size=n) + shift).astype(np.float32), rng.uniform(size=(n, 4)).astype(np.float32))


def _state(server) -> tuple:
    archive = server.service.store.archive
    return (server.service.store.seq, archive.fitness.tobytes(), archive.ids.tobytes(),
            os.path.getsize(server.service.store.journal.path))


def test_info_describes_task_sizes_tessellation_and_policy(client):
    info = client.info()
    assert info["task"] == "ant_uni" and info["genotype_size"] == 6472 and info["descriptor_size"] == 4
    assert info["num_cells"] == CELLS and info["descriptor_bounds"] == [[0.0] * 4, [1.0] * 4]
    assert info["policy"] == {"hidden_sizes": [64, 64], "activation": "relu", "head": "deterministic"}
    assert info["qd_offset"] == pytest.approx(3.24 * 1000)
    assert (info["stochastic"], info["solver"]["solver"]) == (False, "newton")  # how its elites were evaluated
    assert info["start_key"] is None  # each evaluation from its own start (a run's store records its start key)
    rebuilt = Tessellation.from_dict(info["tessellation"])
    np.testing.assert_array_equal(rebuilt.centroids, CVT(CELLS, 4, seed=0).centroids)
    assert info["tessellation"]["quality"]["samples"] == 50_000 and info["tessellation"]["quality"]["mean_distance"] > 0
    assert "seq" not in info and "num_elites" not in info  # Info never changes: the live counts are Metrics'
    assert client.health() == "SERVING"


def test_one_insert_of_several_origins_counts_each_addition_for_the_operator_that_made_it(server, client):
    """Candidates of different origins aiming at one cell are decided together: only the fittest enters,
    under its own origin, where one insert per origin would have added (and counted) both."""
    info = client.info()
    genotypes = np.random.default_rng(0).normal(size=(4, info["genotype_size"])).astype(np.float32)
    cell = np.full((2, 4), 0.5, np.float32)  # rows 0 (ga) and 1 (pg) in the same cell, pg fitter
    descriptors = np.concatenate([cell, [[0.1] * 4, [0.9] * 4]]).astype(np.float32)
    keys = np.arange(8, dtype=np.uint32).reshape(4, 2) + 2**31
    slots = np.array([[0, 4], [1, 4], [2, 4], [3, 4]])
    before = server.service.store.seq
    reply = client.insert(genotypes, [1.0, 2.0, 0.5, 0.5], descriptors, origin=["ga", "pg", "ga", "actor"],
                          metadata={"generation": 7, "eval_key": keys, "eval_slot": slots}, request_id="gen-7")
    assert server.service.store.seq == before + 1  # one request, one journal record
    assert list(reply["status"]) == [Status.NOT_ADDED, Status.NEW, Status.NEW, Status.NEW]
    added = reply["status"] <= Status.IMPROVED
    origins = np.array(["ga", "pg", "ga", "actor"])
    assert {o: int(np.sum(added & (origins == o))) for o in ("ga", "pg", "actor")} == {"ga": 1, "pg": 1, "actor": 1}
    rows = client.query(cells=reply["cells"][1:])
    assert list(rows["origin"]) == ["pg", "ga", "actor"]  # names, as the CLI prints them (they were codes)
    np.testing.assert_array_equal(rows["eval_key"], keys[1:])  # how each elite was evaluated, for replays
    np.testing.assert_array_equal(rows["eval_slot"], slots[1:])
    assert list(rows["generation"]) == [7, 7, 7]
    with ArchiveClient(server.address, token=TOKEN) as resumed:  # a resumed run retries the generation
        again = resumed.insert(genotypes, [1.0, 2.0, 0.5, 0.5], descriptors, origin=["ga", "pg", "ga", "actor"],
                               metadata={"generation": 7, "eval_key": keys, "eval_slot": slots}, request_id="gen-7")
    assert server.service.store.seq == before + 1  # the same answer, nothing applied twice
    np.testing.assert_array_equal(again["status"], reply["status"])


def test_a_repeated_insert_is_answered_with_the_archives_metrics_of_its_first_time(server, client):
    """A resumed run re-posts a generation that had landed after the archive took later ones: the answer's
    metrics are those just after its first time (the run's row of that generation), not the archive's now. A
    request with an id is sent even where the client leaves out every candidate, so its repeat is answered too."""
    info = client.info()
    rng = np.random.default_rng(11)
    genotypes = rng.normal(size=(2, info["genotype_size"])).astype(np.float32)
    descriptors = np.array([[0.31] * 4, [0.69] * 4], np.float32)
    first = client.insert(genotypes, [50.0, 50.0], descriptors, request_id="first")
    after_first = {k: v for k, v in client.metrics().items() if k != "seq"}
    assert first["archive"] == after_first
    client.insert(genotypes, [60.0, 60.0], descriptors, request_id="later")  # the archive moves on
    before = server.service.store.seq
    weak = client.insert(genotypes, [1.0, 1.0], descriptors, request_id="weak")  # the client sends no candidate
    assert weak["sent"] == 0 and server.service.store.seq == before + 1 and weak["archive"]["qd_score"] > 0
    with ArchiveClient(server.address, token=TOKEN) as resumed:
        again = resumed.insert(genotypes, [50.0, 50.0], descriptors, request_id="first")
        assert again["archive"] == after_first != {k: v for k, v in resumed.metrics().items() if k != "seq"}
        assert resumed.insert(genotypes, [1.0, 1.0], descriptors, request_id="weak")["archive"] == weak["archive"]
    assert server.service.store.seq == before + 1


def test_insert_select_metrics_query_match_a_local_archive(client, tessellation):
    rng = np.random.default_rng(0)
    info = client.info()
    reference = Archive(tessellation, info["genotype_size"], info["qd_offset"])
    sent = 0
    for generation in range(8):
        batch = _batch(rng, info, shift=generation * 0.2)
        reply = client.insert(*batch, origin="ga", metadata={"generation": generation})
        expected = reference.insert(*batch, generation=generation)
        np.testing.assert_array_equal(reply["status"], expected.status)
        np.testing.assert_array_equal(reply["cells"], expected.cells)
        sent += reply["sent"]
    assert sent < 8 * 32, "candidates that cannot be added are answered without sending them"
    metrics = client.metrics()
    for key, value in reference.metrics().items():
        assert metrics[key] == pytest.approx(value), key

    chosen = client.select(50, seed=3)
    assert set(chosen["cells"]) <= set(reference.filled_cells)
    np.testing.assert_array_equal(chosen["genotypes"], reference.genotypes[chosen["cells"]])
    assert chosen["genotypes_fetched"] == 0, "this client inserted every elite: no genotype comes back"
    np.testing.assert_array_equal(client.select(50, seed=3)["cells"], chosen["cells"])
    with ArchiveClient(client.address, token=TOKEN) as other:  # another client holds none of them
        fresh = other.select(50, seed=3)
        assert fresh["genotypes_fetched"] == 50
        np.testing.assert_array_equal(fresh["genotypes"], chosen["genotypes"])

    top = client.query(top=5, genotypes=True)
    order = np.argsort(-reference.fitness[reference.filled_cells], kind="stable")[:5]
    np.testing.assert_array_equal(top["cells"], reference.filled_cells[order])
    np.testing.assert_array_equal(top["genotypes"], reference.genotypes[top["cells"]])
    near = client.query(nearest=[0.5] * 4, k=3)
    dist = np.linalg.norm(reference.descriptors[reference.filled_cells] - 0.5, axis=1)
    np.testing.assert_array_equal(near["cells"], reference.filled_cells[np.argsort(dist, kind="stable")[:3]])
    assert "genotypes" not in near
    box = client.query(box=([0.0] * 4, [0.5, 1.0, 1.0, 1.0]))
    assert (box["descriptors"][:, 0] <= 0.5).all() and len(box["cells"]) == int(
        (reference.descriptors[reference.filled_cells, 0] <= 0.5).sum())
    empty = np.flatnonzero(reference.ids < 0)[:1]  # an empty cell asked for is left out of the answer
    by_cells = client.query(cells=np.concatenate([reference.filled_cells[:4], empty]))
    np.testing.assert_array_equal(by_cells["cells"], reference.filled_cells[:4])


def _raw(server, method: str, body: bytes, token: str | None = TOKEN, timeout: float = 10.0):
    channel = grpc.insecure_channel(server.address, options=[("grpc.max_send_message_length", 64 * 2**20)])
    try:
        metadata = (("authorization", f"Bearer {token}"),) if token else ()
        return channel.unary_unary(f"/{SERVICE}/{method}")(body, timeout=timeout, metadata=metadata)
    finally:
        channel.close()


def _insert_body(n=4, g=6472, d=4, **overrides) -> dict:
    body = {"request_id": uuid.uuid4().hex, "genotypes": np.zeros((n, g), np.float32),
            "fitness": np.arange(n, dtype=np.float32), "descriptors": np.full((n, d), 0.5, np.float32)}
    body.update(overrides)
    return {k: v for k, v in body.items() if v is not None}


BAD_INSERTS = [
    ("malformed msgpack", b"\xc1\xff\x00", "request", "malformed msgpack"),
    ("not a map", msgpack.packb([1, 2, 3]), "request", "must be a map"),
    ("wrong dtype", pack(_insert_body(fitness=np.arange(4, dtype=np.float64))), "fitness", "must be float32"),
    ("dtype not allowed", pack(_insert_body(fitness={"dtype": "object", "shape": [4], "data": b"x" * 32})),
     "fitness", "dtype must be one of"),
    ("wrong shape", pack(_insert_body(descriptors=np.zeros((4, 3), np.float32))), "descriptors",
     "shape must be \\[4, 4\\]"),
    ("wrong genotype length", pack(_insert_body(genotypes=np.zeros((4, 6471), np.float32))), "genotypes",
     "shape must be \\[4, 6472\\]"),
    ("short data", pack(_insert_body(fitness={"dtype": "float32", "shape": [4], "data": b"\x00" * 15})), "fitness",
     "data has 15 bytes"),
    ("NaN fitness", pack(_insert_body(fitness=np.array([0, np.nan, 1, 2], np.float32))), "fitness", "must be finite"),
    ("inf descriptor", pack(_insert_body(descriptors=np.array([[0.5, np.inf, 0, 0]] * 4, np.float32))), "descriptors",
     "must be finite"),
    ("missing field", pack(_insert_body(fitness=None)), "fitness", "is required"),
    ("unknown field", pack(_insert_body(fitnes=np.zeros(4, np.float32))), "fitnes", "is not a field of Insert"),
    ("bad origin", pack(_insert_body(origin="mutant")), "origin", "must be one of"),
    ("origin and origins", pack(_insert_body(origin="ga", origins=np.zeros(4, np.uint8))), "origins",
     "either origin .* or origins"),
    ("origin code out of range", pack(_insert_body(origins=np.array([0, 1, 2, 4], np.uint8))), "origins",
     "indices into"),
    ("origins per row", pack(_insert_body(origins=np.zeros(3, np.uint8))), "origins", "shape must be \\[4\\]"),
    ("eval_key dtype", pack(_insert_body(eval_key=np.zeros((4, 2), np.int64))), "eval_key", "must be uint32"),
    ("eval_slot past its batch", pack(_insert_body(eval_slot=np.array([[0, 4], [1, 4], [2, 4], [4, 4]]))),
     "eval_slot", "0 <= slot < batch size"),
    ("negative generation", pack(_insert_body(generation=-1)), "generation", "must be in"),
]


@pytest.mark.parametrize("name, body, field, message", BAD_INSERTS, ids=[b[0] for b in BAD_INSERTS])
def test_bad_inserts_get_invalid_argument_naming_the_field_and_change_nothing(server, client, name, body, field,
                                                                           message):
    client.insert(*_batch(np.random.default_rng(1), client.info()))
    before = _state(server)
    with pytest.raises(grpc.RpcError) as err:
        _raw(server, "Insert", body)
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert f"field '{field}'" in err.value.details()
    assert re.search(message, err.value.details()), err.value.details()
    assert _state(server) == before
    assert client.metrics()["seq"] == before[0]  # still serving


def test_oversized_auth_and_unknown_method(server, client):
    before = _state(server)
    huge = pack(_insert_body(n=400))  # 400 x 6472 float32 > the server's 8 MiB limit
    with pytest.raises(grpc.RpcError) as err:
        _raw(server, "Insert", huge)
    assert err.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
    for token in (None, "wrong-token"):
        with pytest.raises(grpc.RpcError) as err:
            _raw(server, "Insert", pack(_insert_body()), token=token)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with pytest.raises(grpc.RpcError) as err:
            _raw(server, "Metrics", pack({}), token=token)
        assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with pytest.raises(grpc.RpcError) as err:
        _raw(server, "Delete", pack({}))
    assert err.value.code() == grpc.StatusCode.UNIMPLEMENTED
    assert _state(server) == before and client.health() == "SERVING"


def test_a_request_with_more_than_one_authorization_header_is_refused(server, client):
    """Two `authorization` headers, the wrong one first or last, are refused on every method, and nothing
    changes (the last header used to decide: wrong-then-right was let in)."""
    before = _state(server)
    channel = grpc.insecure_channel(server.address)
    try:
        for headers in [("Bearer wrong", f"Bearer {TOKEN}"), (f"Bearer {TOKEN}", "Bearer wrong"),
                        (f"Bearer {TOKEN}", f"Bearer {TOKEN}")]:
            metadata = tuple(("authorization", h) for h in headers)
            for method, body in [("Insert", _insert_body()), ("Metrics", {}), ("Info", {}), ("Select", {"n": 1}),
                                 ("Query", {"by": "top", "k": 1})]:
                with pytest.raises(grpc.RpcError) as err:
                    channel.unary_unary(f"/{SERVICE}/{method}")(pack(body), timeout=10, metadata=metadata)
                assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED, (headers, method)
                assert "exactly one authorization header" in err.value.details()
    finally:
        channel.close()
    assert _state(server) == before


def test_bad_select_query_and_watch_requests(server, client):
    for method, body, field in [
        ("Select", {"n": 0}, "n"), ("Select", {"n": 5, "seed": "x"}, "seed"),
        ("Query", {"by": "everything"}, "by"), ("Query", {"by": "cells", "cells": np.array([CELLS], np.int64)},
                                                "cells"),
        ("Query", {"by": "nearest", "descriptor": np.zeros(3, np.float32), "k": 1}, "descriptor"),
        ("Query", {"by": "top"}, "k"), ("Info", {"verbose": True}, "verbose"),
    ]:
        with pytest.raises(grpc.RpcError) as err:
            _raw(server, method, pack(body))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and f"field '{field}'" in err.value.details()
    with pytest.raises(grpc.RpcError) as err:
        _raw(server, "Select", pack({"n": 3}))
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION  # the archive is empty
    channel = grpc.insecure_channel(server.address)
    with pytest.raises(grpc.RpcError) as err:
        next(channel.unary_stream(f"/{SERVICE}/Watch")(pack({"metrics_every_s": -1}), timeout=5,
                                                        metadata=(("authorization", f"Bearer {TOKEN}"),)))
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    channel.close()


def test_fuzz_every_method_with_random_bytes(server, client):
    client.insert(*_batch(np.random.default_rng(2), client.info()))
    before = _state(server)
    rng = np.random.default_rng(1234)
    channel = grpc.insecure_channel(server.address)
    metadata = (("authorization", f"Bearer {TOKEN}"),)
    codes = set()
    for method in ("Info", "Insert", "Select", "Metrics", "Query", "Snapshot", "Watch"):
        for _ in range(25):
            body = rng.bytes(int(rng.integers(1, 300)))
            try:
                if method == "Watch":
                    next(channel.unary_stream(f"/{SERVICE}/{method}")(body, timeout=5, metadata=metadata))
                else:
                    channel.unary_unary(f"/{SERVICE}/{method}")(body, timeout=5, metadata=metadata)
            except grpc.RpcError as err:
                codes.add(err.code())
    channel.close()
    assert codes <= {grpc.StatusCode.INVALID_ARGUMENT}, codes
    assert _state(server)[:3] == before[:3] and client.health() == "SERVING"


def test_retried_insert_is_applied_once(server, client, tessellation):
    """A request sent twice (as after a lost reply) is answered twice with the first answer, and the archive,
    its journal and its seq are those of one insert, as a local archive given the batch once says."""
    rng = np.random.default_rng(11)
    genotypes, fitness, descriptors = _batch(rng, client.info(), n=16)
    body = pack(_insert_body(n=16, genotypes=genotypes, fitness=fitness, descriptors=descriptors))
    first = unpack_trusted(_raw(server, "Insert", body))
    journal_size = os.path.getsize(server.service.store.journal.path)
    second = unpack_trusted(_raw(server, "Insert", body))
    assert not first["duplicate"] and second["duplicate"]
    np.testing.assert_array_equal(first["ids"], second["ids"])
    np.testing.assert_array_equal(first["status"], second["status"])
    reference = Archive(tessellation, genotypes.shape[1])
    reference.insert(genotypes, fitness, descriptors)
    archive = server.service.store.archive
    np.testing.assert_array_equal(archive.fitness, reference.fitness)
    np.testing.assert_array_equal(archive.genotypes, reference.genotypes)
    assert first["seq"] == second["seq"] == server.service.store.seq == 1
    assert os.path.getsize(server.service.store.journal.path) == journal_size  # nothing journaled twice
    assert client.metrics()["num_elites"] == reference.num_elites == int(np.sum(first["status"] == Status.NEW)) > 1


def test_watch_streams_insert_events_and_metrics(server, client):
    events, watching = [], threading.Event()

    def read():
        for event in client.watch(metrics_every_s=0.2, timeout=20):
            events.append(event)
            watching.set()  # the stream is open: its first message has come
            if event["event"] == "insert" or len(events) > 200:
                return

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert watching.wait(timeout=20), "Watch sent nothing"
    while reader.is_alive() and sum(e["event"] == "metrics" for e in events) < 2:  # a periodic one before the insert
        time.sleep(0.01)
    client.insert(*_batch(np.random.default_rng(3), client.info()))
    reader.join(timeout=20)
    assert not reader.is_alive(), "no insert event came"
    inserts = [e for e in events if e["event"] == "insert"]
    assert events[0]["event"] == "metrics" and len(inserts) == 1
    assert any(e["event"] == "metrics" for e in events[1:-1]), "periodic metrics between inserts"
    assert inserts[0]["new"] > 0 and inserts[0]["num_elites"] == inserts[0]["new"] and inserts[0]["seq"] == 1


def test_tls_with_a_self_signed_certificate(tmp_path, tessellation):
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"], check=True, capture_output=True)
    store = create_store(str(tmp_path / "a"), "ant_uni", tessellation)
    srv = ArchiveServer(store, token=TOKEN, tls=(cert.read_bytes(), key.read_bytes()))
    try:
        with ArchiveClient(srv.address, token=TOKEN, tls=str(cert)) as secure:
            assert secure.info()["task"] == "ant_uni"
        with ArchiveClient(srv.address, token=TOKEN, timeout=3, retries=0) as plain:
            with pytest.raises(grpc.RpcError) as err:
                plain.metrics()
            assert err.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        srv.stop(grace=1)


# ---- a real server process: SIGKILL during inserts, SIGTERM drain, the CLI ------------------


def _start_server(directory: str, *extra: str) -> tuple[subprocess.Popen, str]:
    return start_server(directory, *extra, cells=CELLS)


def test_sigkill_during_inserts_loses_no_acknowledged_insert(tmp_path):
    directory = str(tmp_path / "archive")
    proc, address = _start_server(directory)
    client = ArchiveClient(address, token=TOKEN, timeout=5, retries=0)
    info = client.info()
    rng = np.random.default_rng(5)
    batches = [_batch(rng, info, n=64, shift=i * 0.05) for i in range(400)]
    acked, in_flight = [], []

    def stream():
        for i, batch in enumerate(batches):
            request_id = f"req-{i}"
            in_flight[:] = [(request_id, batch)]
            try:
                client.insert(*batch, request_id=request_id)
            except grpc.RpcError:
                return
            acked.append((request_id, batch))
            in_flight.clear()

    writer = threading.Thread(target=stream, daemon=True)
    writer.start()
    deadline = time.monotonic() + 120
    while len(acked) < 25:  # until 25 inserts are acknowledged; a writer that stopped early fails the test
        assert writer.is_alive(), f"the writer stopped after {len(acked)} acknowledged inserts"
        assert time.monotonic() < deadline, f"only {len(acked)} inserts acknowledged in 120 s"
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    writer.join(timeout=30)
    client.close()

    proc, address = _start_server(directory)  # same directory: recovery
    try:
        with ArchiveClient(address, token=TOKEN) as fresh:
            recovered = fresh.query(box=([0.0] * 4, [1.0] * 4), genotypes=True)
            seq = fresh.metrics()["seq"]
            reference = Archive(Tessellation.from_dict(info["tessellation"]), info["genotype_size"])
            for _, batch in acked:
                reference.insert(*batch)
            if seq == len(acked) + 1:  # the in-flight insert reached the journal before the kill
                reference.insert(*in_flight[0][1])
            assert seq in (len(acked), len(acked) + 1)
            filled = reference.filled_cells
            np.testing.assert_array_equal(recovered["cells"], filled)
            np.testing.assert_array_equal(recovered["ids"], reference.ids[filled])
            np.testing.assert_array_equal(recovered["fitness"], reference.fitness[filled])
            np.testing.assert_array_equal(recovered["genotypes"], reference.genotypes[filled])
            if in_flight:  # its retry after the restart is applied exactly once
                request_id, batch = in_flight[0]
                fresh.insert(*batch, request_id=request_id)
                assert fresh.metrics()["seq"] == len(acked) + 1
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def test_sigterm_drains_snapshots_and_the_cli_reads_the_archive(tmp_path):
    directory = str(tmp_path / "archive")
    proc, address = _start_server(directory)
    with ArchiveClient(address, token=TOKEN) as client:
        info = client.info()
        rng = np.random.default_rng(6)
        for i in range(5):
            client.insert(*_batch(rng, info, shift=i * 0.1), origin="pg", metadata={"generation": i})
        metrics = client.metrics()

    common = ["--address", address, "--token", TOKEN]
    out = subprocess.run([GACQD, "archive", "metrics", *common], check=True, capture_output=True, text=True).stdout
    assert json.loads(out)["num_elites"] == metrics["num_elites"]
    out = subprocess.run([GACQD, "archive", "info", *common], check=True, capture_output=True, text=True).stdout
    assert json.loads(out)["genotype_size"] == 6472
    out = subprocess.run([GACQD, "archive", "query", *common, "--top", "3"], check=True, capture_output=True,
                         text=True).stdout
    top = json.loads(out)
    assert len(top["fitness"]) == 3 and top["fitness"][0] == pytest.approx(metrics["max_fitness"])
    csv_path, png_path = tmp_path / "elites.csv", tmp_path / "archive.png"
    subprocess.run([GACQD, "archive", "export", *common, "--out", str(csv_path)], check=True, capture_output=True)
    lines = csv_path.read_text().splitlines()
    assert lines[0].startswith("cell,id,fitness,d0,d1,d2,d3,generation,origin")
    assert len(lines) == 1 + metrics["num_elites"] and ",pg," in lines[1]
    subprocess.run([GACQD, "archive", "plot", *common, "--out", str(png_path)], check=True, capture_output=True)
    with Image.open(png_path) as png:
        assert png.format == "PNG" and int(png.text["Elites"]) == metrics["num_elites"]  # every elite drawn
    bad = subprocess.run([GACQD, "archive", "metrics", "--address", address], capture_output=True, text=True)
    assert bad.returncode != 0 and "UNAUTHENTICATED" in bad.stderr

    proc.send_signal(signal.SIGTERM)
    assert proc.wait(timeout=60) == 0
    assert os.path.getsize(os.path.join(directory, "journal.log")) == 0  # everything is in the snapshot
    proc, address = _start_server(directory)
    try:
        with ArchiveClient(address, token=TOKEN) as client:
            assert client.metrics() == metrics
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)


def test_the_readmes_client_snippet_runs_as_written(server):
    """The README's `ArchiveClient` lines, run against a served ant_uni archive (its address and token put in):
    they left `genotypes` undefined, and `query()`'s origins came back as codes."""
    readme = open(os.path.join(os.path.dirname(os.path.dirname(__file__)), "README.md")).read()
    snippet = next(block for block in readme.split("```python")[1:] if "ArchiveClient(" in block).split("```")[0]
    namespace: dict = {}
    exec(snippet.replace('"127.0.0.1:50051"', repr(server.address)).replace('token="T"', f"token={TOKEN!r}"),
         namespace)
    assert namespace["parents"].shape == (128, namespace["size"])
    best = namespace["best"]
    assert list(best["origin"]) == ["ga"] and best["genotypes"].shape == (1, namespace["size"])
