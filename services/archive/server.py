"""The archive service: an `ArchiveStore` behind gRPC generic handlers with msgpack payloads.

Service `gacqd.archive.v1.Archive` (see docs/archive-protocol.md) plus standard health checking
(`grpc.health.v1.Health/Check`). Bad requests are answered with INVALID_ARGUMENT naming the field and
change nothing; a missing or wrong bearer token gets UNAUTHENTICATED; an answer that would not fit in a
message, or a Watch past the bound on open streams, RESOURCE_EXHAUSTED; an insert whose journal write
failed, UNAVAILABLE (nothing was applied); anything unforeseen, INTERNAL (and a log line), never UNKNOWN.
"""

from __future__ import annotations

import hmac
import logging
import queue
import signal
import threading
import time
from collections.abc import Callable, Iterator
from concurrent import futures

import grpc
import numpy as np

from archive_store.archive import ORIGINS, Status
from archive_store.store import ArchiveStore, JournalWriteError, RequestIdReused
from services.archive.wire import DEFAULT_MAX_MESSAGE_BYTES, HEALTH_SERVICE, SERVICE, Message, WireError, decode, encode

MAX_SELECT = 65_536
MAX_QUERY = 100_000
ROW_BYTES = 256  # an answer row's fields besides its genotype, with room for msgpack's framing
log = logging.getLogger("gacqd.archive")
_CLOSED = object()  # put in a Watch stream's queue when the call ends or the server stops


class TooLarge(Exception):
    """A request whose answer (or a stream the server cannot take on): RESOURCE_EXHAUSTED."""


def _offer(events: queue.Queue, item) -> None:
    """Put `item` in a stream's queue without blocking: a slow watcher loses its oldest event."""
    while True:
        try:
            events.put_nowait(item)
            return
        except queue.Full:
            try:
                events.get_nowait()
            except queue.Empty:
                pass


class ArchiveService:
    """The RPC handlers over one store. Each handler decodes, validates fully, then acts.

    `max_message_bytes` bounds every answer (checked before it is built); at most `max_streams` Watch
    streams are open at once, so the worker threads left serve the unary calls whatever the streams do.
    """

    def __init__(self, store: ArchiveStore | None, token: str | None = None,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, max_streams: int = 8):
        if token is not None and (not isinstance(token, str) or not token):
            raise ValueError("token must be a non-empty string (or None: no token)")
        self.store = store
        self.token = token
        self.max_message_bytes = max_message_bytes
        self.max_streams = max_streams
        self.stopping = threading.Event()
        self._watchers: list[queue.Queue] = []
        self._watchers_lock = threading.Lock()
        self._rng = np.random.default_rng()

    # ---- plumbing ----------------------------------------------------------------------------

    def handlers(self) -> list[grpc.GenericRpcHandler]:
        unary = {name: grpc.unary_unary_rpc_method_handler(self._unary(fn)) for name, fn in (
            ("Info", self.info), ("Insert", self.insert), ("Select", self.select), ("Metrics", self.metrics),
            ("Query", self.query), ("Snapshot", self.snapshot))}
        unary["Watch"] = grpc.unary_stream_rpc_method_handler(self._stream(self.watch))
        health = {"Check": grpc.unary_unary_rpc_method_handler(self.health_check)}
        return [grpc.method_handlers_generic_handler(SERVICE, unary),
                grpc.method_handlers_generic_handler(HEALTH_SERVICE, health)]

    def _authorize(self, context: grpc.ServicerContext) -> None:
        if self.token is None:
            return
        given = [value for key, value in context.invocation_metadata() if key == "authorization"]
        if len(given) > 1:  # which one would count is the proxy's guess: refused, as strict servers do
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "exactly one authorization header, got several")
        if not hmac.compare_digest((given or [""])[0].encode(), f"Bearer {self.token}".encode()):
            context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or wrong bearer token")

    def _request(self, body: bytes, context: grpc.ServicerContext, method: str) -> Message:
        self._authorize(context)
        try:
            return decode(body, method)
        except WireError as err:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(err))

    def _unary(self, fn: Callable[[Message], dict]) -> Callable[[bytes, grpc.ServicerContext], bytes]:
        method = fn.__name__.capitalize()

        def handler(body: bytes, context: grpc.ServicerContext) -> bytes:
            request = self._request(body, context, method)
            try:
                return encode(fn(request))
            except Exception as err:  # noqa: BLE001 - every failure gets its status (see _abort)
                self._abort(context, method, err)

        return handler

    @staticmethod
    def _abort(context: grpc.ServicerContext, method: str, err: Exception) -> None:
        """Answer a failed call with the status its exception means."""
        if isinstance(err, JournalWriteError):
            log.error("%s refused: %s", method, err)
            code = grpc.StatusCode.INTERNAL if err.damaged else grpc.StatusCode.UNAVAILABLE
            context.abort(code, f"the insert was not applied: {err}")
        if isinstance(err, (RequestIdReused, LookupError)):
            context.abort(grpc.StatusCode.FAILED_PRECONDITION, str(err))
        if isinstance(err, TooLarge):
            context.abort(grpc.StatusCode.RESOURCE_EXHAUSTED, str(err))
        if isinstance(err, ValueError):  # WireError included
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(err))
        log.exception("%s failed unexpectedly", method)
        context.abort(grpc.StatusCode.INTERNAL, f"{method} failed: {type(err).__name__}: {err}")

    def _stream(self, fn: Callable[[Message, grpc.ServicerContext], Iterator[dict]]):
        def handler(body: bytes, context: grpc.ServicerContext) -> Iterator[bytes]:
            request = self._request(body, context, "Watch")
            try:
                events = fn(request, context)
                first = next(events, None)  # validation (and the bound on streams) happens before the first event
            except Exception as err:  # noqa: BLE001
                self._abort(context, "Watch", err)
            if first is not None:
                yield encode(first)
                for event in events:
                    yield encode(event)

        return handler

    # ---- methods -----------------------------------------------------------------------------

    def info(self, req: Message) -> dict:
        """What never changes for this archive (cacheable): the live counts are in `metrics`."""
        req.done()
        return {**self.store.info, **self.store.archive.description()}

    def insert(self, req: Message) -> dict:
        archive = self.store.archive
        request_id = req.str("request_id", max_length=128)
        fitness = req.array("fitness", "float32", [None], finite=True)
        b = len(fitness)
        descriptors = req.array("descriptors", "float32", [b, archive.tessellation.descriptor_size], finite=True)
        genotypes = req.array("genotypes", "float32", [b, archive.genotype_size], finite=True)
        origin = req.str("origin", ORIGINS, default="ga")
        origins = req.array("origins", "uint8", [b], required=False)
        if origins is not None:
            if "origin" in req.fields:
                raise WireError("origins", "give either origin (one for the batch) or origins (one per row), not both")
            if b and origins.max() >= len(ORIGINS):
                raise WireError("origins", f"must be indices into {list(ORIGINS)} (0 to {len(ORIGINS) - 1})")
        generation = req.int("generation", default=0, low=0, high=2**62)
        parents = req.array("parents", "int64", [b, 2], required=False)
        eval_key = req.array("eval_key", "uint32", [b, 2], required=False)
        eval_slot = req.array("eval_slot", "int64", [b, 2], required=False)
        if eval_slot is not None and b and (eval_slot.min() < 0 or np.any(eval_slot[:, 0] >= eval_slot[:, 1])):
            raise WireError("eval_slot", "rows must be [slot, batch size] with 0 <= slot < batch size")
        digest = req.str("batch_digest", default="", max_length=64)
        batch_index = req.array("batch_index", "int64", [b], required=False)
        if batch_index is not None and b and (batch_index[0] < 0 or np.any(np.diff(batch_index) <= 0)):
            raise WireError("batch_index", "must be increasing positions >= 0 (of these rows in the whole batch)")
        req.done()
        result, duplicate = self.store.insert(request_id, genotypes, fitness, descriptors,
                                              origin if origins is None else origins, generation, parents,
                                              eval_key, eval_slot, digest=digest or None, batch_index=batch_index)
        cell_fitness = np.where(result.cells >= 0, archive.fitness[np.maximum(result.cells, 0)], -np.inf)
        if not duplicate:
            self._publish(result)
        reply = {"status": result.status, "cells": result.cells, "ids": result.ids,
                 "cell_fitness": cell_fitness.astype(np.float32), "duplicate": duplicate, "seq": self.store.seq}
        if result.index is not None:
            reply["batch_index"] = result.index
        if result.metrics is not None:
            reply["archive"] = result.metrics  # as just after the insert (a repeat: after its first time)
        return reply

    def select(self, req: Message) -> dict:
        archive = self.store.archive
        n = req.int("n", low=1, high=MAX_SELECT)
        seed = req.int("seed", default=-1, low=0, high=2**63 - 1)  # left out: a fresh random choice
        uniforms = req.array("uniforms", "float32", [n], required=False, finite=True)
        with_genotypes = req.bool("genotypes", False)
        known = req.array("known_ids", "int64", [None], required=False)
        req.done()
        if uniforms is not None:
            if seed >= 0:
                raise WireError("uniforms", "give either seed or uniforms, not both")
            if np.any((uniforms < 0) | (uniforms >= 1)):
                raise WireError("uniforms", "must be in [0, 1)")
        self._check_size("n", n, with_genotypes)
        rng = np.random.default_rng(seed) if seed >= 0 else self._rng
        with self.store.lock:
            cells = archive.select(n, rng) if uniforms is None else archive.select_at(uniforms)
            out = archive.rows(cells)
            if with_genotypes:
                need = np.flatnonzero(~np.isin(out["ids"], known)) if known is not None else np.arange(n)
                out["genotype_index"] = need
                out["genotypes"] = archive.genotypes[cells[need]]
        return out

    def metrics(self, req: Message) -> dict:
        req.done()
        with self.store.lock:
            return {**self.store.archive.metrics(), "seq": self.store.seq}

    def query(self, req: Message) -> dict:
        archive = self.store.archive
        d = archive.tessellation.descriptor_size
        by = req.str("by", ("cells", "nearest", "top", "box"))
        with_genotypes = req.bool("genotypes", False)
        limit = req.int("limit", default=MAX_QUERY, low=1, high=MAX_QUERY)
        with self.store.lock:
            if by == "cells":
                cells = req.array("cells", "int64", [None])
                try:
                    cells = archive.in_cells(cells)
                except ValueError as err:
                    raise WireError("cells", str(err).removeprefix("cells ")) from None
            elif by == "nearest":
                target = req.array("descriptor", "float32", [d], finite=True)
                cells = archive.nearest(target, req.int("k", low=1, high=MAX_QUERY))
            elif by == "top":
                cells = archive.top(req.int("k", low=1, high=MAX_QUERY))
            else:
                low = req.array("low", "float32", [d], finite=True)
                high = req.array("high", "float32", [d], finite=True)
                cells = archive.in_box(low, high)
            req.done()
            self._check_size("limit", len(cells[:limit]), with_genotypes)
            return archive.rows(cells[:limit], genotypes=with_genotypes)

    def _check_size(self, field: str, rows: int, with_genotypes: bool) -> None:
        """Refuse, before building it, an answer of `rows` rows that would not fit in one message."""
        row_bytes = ROW_BYTES + (4 * self.store.archive.genotype_size if with_genotypes else 0)
        if rows * row_bytes > self.max_message_bytes:
            most = self.max_message_bytes // row_bytes
            what = f"{rows:,} rows with genotypes of {self.store.archive.genotype_size:,} float32" if with_genotypes \
                else f"{rows:,} rows"
            raise TooLarge(f"field '{field}': {what} are about {rows * row_bytes / 2**20:,.0f} MiB, over the server's "
                           f"message limit of {self.max_message_bytes / 2**20:,.0f} MiB: ask for at most {most:,} "
                           "per call")

    def snapshot(self, req: Message) -> dict:
        req.done()
        return self.store.snapshot()

    def watch(self, req: Message, context: grpc.ServicerContext) -> Iterator[dict]:
        """Insert events and periodic metrics, ending as soon as the call ends or the server stops."""
        every = req.float("metrics_every_s", 5.0, 0.05, 3600.0)
        req.done()
        events: queue.Queue = queue.Queue(maxsize=1024)
        with self._watchers_lock:
            if len(self._watchers) >= self.max_streams:
                raise TooLarge(f"{len(self._watchers)} Watch streams are open, the most this server keeps (so that "
                               "the other calls are always served): close one, or retry later")
            self._watchers.append(events)
        context.add_callback(lambda: _offer(events, _CLOSED))  # a cancelled or finished call wakes the stream
        try:
            yield {"event": "metrics", **self.store.archive.metrics(), "seq": self.store.seq}
            while not self.stopping.is_set():
                try:
                    event = events.get(timeout=every)
                except queue.Empty:
                    event = {"event": "metrics", **self.store.archive.metrics(), "seq": self.store.seq}
                if event is _CLOSED:
                    return
                yield event
        finally:
            with self._watchers_lock:
                self._watchers.remove(events)

    @property
    def open_streams(self) -> int:
        with self._watchers_lock:
            return len(self._watchers)

    def close_streams(self) -> None:
        """End every open Watch stream now (the server is stopping)."""
        self.stopping.set()
        with self._watchers_lock:
            for events in self._watchers:
                _offer(events, _CLOSED)

    def _publish(self, result) -> None:
        changed = np.unique(result.cells[result.status <= Status.IMPROVED]).astype(np.int64)
        event = {"event": "insert", "seq": self.store.seq, **{s.name.lower(): result.count(s) for s in Status},
                 "cells": changed, **self.store.archive.metrics()}
        with self._watchers_lock:
            for events in self._watchers:
                _offer(events, event)  # a slow watcher loses its oldest event, never blocks inserts

    def health_check(self, body: bytes, context: grpc.ServicerContext) -> bytes:
        """grpc.health.v1 Check, hand-encoded: request field 1 = service name; response field 1 = status."""
        service = _protobuf_string_field_1(body)
        if service is None:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, "malformed HealthCheckRequest")
        if service not in ("", SERVICE):
            context.abort(grpc.StatusCode.NOT_FOUND, f"unknown service {service!r}")
        return b"\x08\x02" if self.stopping.is_set() else b"\x08\x01"  # NOT_SERVING / SERVING


def _protobuf_string_field_1(body: bytes) -> str | None:
    if not body:
        return ""
    if body[0] != 0x0A:
        return None
    length, shift, i = 0, 0, 1
    while i < len(body):
        byte = body[i]
        length |= (byte & 0x7F) << shift
        i += 1
        if not byte & 0x80:
            break
        shift += 7
    try:
        return body[i:i + length].decode() if i + length == len(body) else None
    except UnicodeDecodeError:
        return None


class PortUnavailable(OSError):
    """The address could not be bound (a port in use, a host not of this machine)."""


class ArchiveServer:
    """A running archive server: gRPC on `host:port` (port 0 picks one), optional token and TLS.

    `store`: the store, or a function that opens it, called once the port is bound (so a port in use leaves
    no files behind). Of its `max_workers` threads at most `max_streams` (default: half) serve Watch streams.
    """

    def __init__(self, store: ArchiveStore | Callable[[], ArchiveStore], host: str = "127.0.0.1", port: int = 0,
                 token: str | None = None, tls: tuple[bytes, bytes] | None = None,
                 max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES, max_workers: int = 16,
                 max_streams: int | None = None):
        max_streams = max_workers // 2 if max_streams is None else max_streams
        if not 0 <= max_streams < max_workers:
            raise ValueError(f"max_streams must be in [0, max_workers - 1] = [0, {max_workers - 1}], got {max_streams}")
        self.service = ArchiveService(None, token, max_message_bytes, max_streams)  # its store: once bound
        options = [("grpc.max_receive_message_length", max_message_bytes),
                   ("grpc.max_send_message_length", max_message_bytes), ("grpc.so_reuseport", 0)]
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=max_workers), options=options,
                                  handlers=self.service.handlers())
        address = f"{host}:{port}"
        try:
            if tls is None:
                self.port = self.server.add_insecure_port(address)
            else:
                cert, key = tls
                self.port = self.server.add_secure_port(address, grpc.ssl_server_credentials([(key, cert)]))
        except RuntimeError:  # grpc: "Failed to bind"
            self.port = 0
        if self.port == 0:
            raise PortUnavailable(f"could not listen on {address}: the port is in use, or the host is not an "
                                  "address of this machine")
        self.service.store = store() if callable(store) else store
        self.address = f"{host}:{self.port}"
        self.server.start()

    def stop(self, grace: float = 10.0) -> dict:
        """Drain: refuse new calls, end the Watch streams, let in-flight calls finish (up to `grace` s),
        snapshot, close."""
        self.service.close_streams()
        self.server.stop(grace).wait()
        snapshot = self.service.store.snapshot()
        self.service.store.close()
        return snapshot


def serve_forever(server: ArchiveServer, grace: float = 10.0) -> None:
    """Block until SIGTERM or SIGINT, then drain, snapshot and return."""
    # The handler takes no lock: it runs on the main thread between two bytecodes, where the wait may hold one
    # (a threading.Event's, set from here, deadlocked). The loop sees the signal within 0.2 s.
    signalled: list[int] = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda number, _: signalled.append(number))
    while not signalled:
        time.sleep(0.2)
    started = time.perf_counter()
    snapshot = server.stop(grace)
    log.warning("archive server stopped in %.2f s; snapshot seq %d with %d elites", time.perf_counter() - started,
                snapshot["seq"], snapshot["num_elites"])
