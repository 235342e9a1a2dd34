"""`ArchiveClient`: the archive service from Python, with deadlines, safe retries and less traffic.

Genotypes travel only when needed: a candidate that cannot be added (its cell's elite, as last seen, is
at least as fit; elites only get fitter, so the check is safe) or that another candidate of the batch
beats is answered locally without sending its genotype, and `select` does not bring back genotypes of
elites this client already holds.
"""

from __future__ import annotations

import collections
import logging
import time
import uuid
from collections.abc import Iterator

import grpc
import numpy as np

from archive_store.archive import Status, batch_digest, origin_codes, origin_names, plan_insert
from archive_store.serialization import unpack_trusted
from archive_store.store import RequestIdReused
from archive_store.tessellation import Tessellation
from services.archive.wire import DEFAULT_MAX_MESSAGE_BYTES, HEALTH_SERVICE, SERVICE, encode

RETRYABLE = (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
log = logging.getLogger("gacqd.archive")


class ArchiveClient:
    """Client of `gacqd.archive.v1.Archive` at `address` ("host:port").

    `tls`: None (plain), True (system roots) or the PEM bytes / path of the CA certificate to trust.
    `reconnect_s`: how long a call keeps retrying (the same request, so an insert keeps its request id) while
    the service is unreachable, as while it restarts; 0: `retries` quick retries only.
    """

    def __init__(self, address: str, token: str | None = None, tls: bool | bytes | str | None = None,
                 timeout: float = 30.0, retries: int = 3, max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
                 genotype_cache: int | None = None, reconnect_s: float = 0.0):
        options = [("grpc.max_receive_message_length", max_message_bytes),
                   ("grpc.max_send_message_length", max_message_bytes)]
        if tls is None:
            self._channel = grpc.insecure_channel(address, options=options)
        else:
            roots = None
            if isinstance(tls, str):
                with open(tls, "rb") as f:
                    roots = f.read()
            elif isinstance(tls, bytes):
                roots = tls
            self._channel = grpc.secure_channel(address, grpc.ssl_channel_credentials(roots), options=options)
        self.address = address
        self.timeout = timeout
        self.retries = retries
        self.reconnect_s = reconnect_s
        self._metadata = (("authorization", f"Bearer {token}"),) if token else ()
        self._info: dict | None = None
        self._tessellation: Tessellation | None = None
        self._thresholds: np.ndarray | None = None  # last seen elite fitness per cell (a lower bound)
        self._genotypes: collections.OrderedDict[int, np.ndarray] = collections.OrderedDict()
        self._genotype_cache = genotype_cache

    # ---- transport ---------------------------------------------------------------------------

    def _call(self, method: str, request: dict, retry: bool = True, timeout: float | None = None) -> dict:
        rpc = self._channel.unary_unary(f"/{SERVICE}/{method}")
        body = encode(request)
        attempts = 1 + (self.retries if retry else 0)
        start, attempt = time.monotonic(), 0
        while True:
            try:
                reply = rpc(body, timeout=timeout or self.timeout, metadata=self._metadata)
                if attempt >= attempts:
                    log.warning("the archive service at %s answered again after %.1f s; %s was retried as the same "
                                "request", self.address, time.monotonic() - start, method)
                return unpack_trusted(reply)
            except grpc.RpcError as err:
                attempt += 1
                waited = time.monotonic() - start
                if err.code() not in RETRYABLE or not retry or (attempt >= attempts and waited >= self.reconnect_s):
                    raise
                if attempt == attempts:
                    log.warning("the archive service at %s is unreachable (%s); retrying %s as the same request "
                                "for up to %.0f s", self.address, err.code().name, method, self.reconnect_s)
                time.sleep(min(2.0, 0.1 * 2 ** min(attempt - 1, 5)))

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> ArchiveClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- methods -----------------------------------------------------------------------------

    def info(self) -> dict:
        """Task, genotype and descriptor sizes, bounds, cells, tessellation, policy definition, ..."""
        if self._info is None:
            self._info = self._call("Info", {})
            self._tessellation = Tessellation.from_dict(self._info["tessellation"])
            self._thresholds = np.full(self._info["num_cells"], -np.inf, np.float32)
            self._cell_ids = np.full(self._info["num_cells"], -1, np.int64)  # last seen elite id per cell
        return self._info

    def health(self) -> str:
        """'SERVING' or 'NOT_SERVING' (standard grpc.health.v1 Check)."""
        reply = self._channel.unary_unary(f"/{HEALTH_SERVICE}/Check")(b"", timeout=self.timeout)
        return {b"\x08\x01": "SERVING", b"\x08\x02": "NOT_SERVING"}.get(reply, "UNKNOWN")

    def insert(self, genotypes, fitness, descriptors, origin="ga", metadata: dict | None = None,
               request_id: str | None = None) -> dict:
        """Insert a batch in one request; returns `status` (archive_store.Status values), `cells` and `ids`
        per candidate, and `archive`: the archive's metrics just after it (None where nothing was sent).

        `origin`: one origin for the batch (`"ga"`), or one per candidate (names or codes), so that a whole
        generation is one insert and each addition is counted for the operator that made it. `metadata`
        may hold `generation` (int) and per candidate [B, 2] arrays: `parents` (int64 ids, -1 for none),
        `eval_key` (the uint32 per-policy keys it was evaluated with) and `eval_slot` (slot, batch size of
        the evaluator call). Retried on transport errors with the same request id, so it is applied once; the
        request carries a digest of the whole batch (before the candidates that cannot enter are left out),
        and a request id already used for another batch raises `RequestIdReused`.
        """
        info = self.info()
        fitness = np.asarray(fitness, np.float32).reshape(-1)
        b = len(fitness)
        origins = origin_codes(origin, b)
        descriptors = np.asarray(descriptors, np.float32).reshape(b, info["descriptor_size"])
        genotypes = np.asarray(genotypes, np.float32)
        if genotypes.shape != (b, info["genotype_size"]):
            raise ValueError(f"genotypes must have shape [{b}, {info['genotype_size']}], got {list(genotypes.shape)}")
        metadata = metadata or {}
        rows = {}
        for name, dtype in (("parents", np.int64), ("eval_key", np.uint32), ("eval_slot", np.int64)):
            if metadata.get(name) is not None:
                rows[name] = np.asarray(metadata[name], dtype).reshape(b, 2)

        # the archive's own decision against the elites last seen here: the candidates that may be added
        status, cells = plan_insert(self._tessellation, fitness, descriptors, self._thresholds, self._cell_ids,
                                    valid=np.all(np.isfinite(genotypes), axis=1))
        send = np.flatnonzero(np.isin(status, (Status.NEW, Status.IMPROVED)))
        status[send] = Status.NOT_ADDED  # until the service answers
        ids = np.full(b, -1, np.int64)
        archive = None
        if len(send) or request_id is not None:  # a request id: sent even empty, so its answer is kept for a repeat
            generation = int(metadata.get("generation", 0))
            request = {"request_id": request_id or uuid.uuid4().hex, "genotypes": genotypes[send],
                       "fitness": fitness[send], "descriptors": descriptors[send], "origins": origins[send],
                       "generation": generation, **{name: values[send] for name, values in rows.items()},
                       "batch_digest": batch_digest(genotypes, fitness, descriptors, origins, generation, **rows),
                       "batch_index": send.astype(np.int64)}
            try:
                reply = self._call("Insert", request)
            except grpc.RpcError as err:
                if err.code() == grpc.StatusCode.FAILED_PRECONDITION:
                    raise RequestIdReused(request["request_id"]) from err
                raise
            # A repeat is answered as first sent, which may be other rows than this call's (a resumed run's
            # fresh client leaves out fewer): the answer says where its rows stand in the batch.
            answered = reply.get("batch_index", send)
            status[answered], cells[answered], ids[answered] = reply["status"], reply["cells"], reply["ids"]
            np.maximum.at(self._thresholds, reply["cells"], reply["cell_fitness"])
            for i in answered[ids[answered] >= 0]:
                self._remember(int(cells[i]), int(ids[i]), genotypes[i])
            archive = reply.get("archive")
        return {"status": status, "cells": cells, "ids": ids, "sent": len(send), "archive": archive}

    def _remember(self, cell: int, elite_id: int, genotype: np.ndarray | None = None) -> None:
        """Track the elite of `cell`; a replaced elite's genotype is dropped from the cache."""
        previous = int(self._cell_ids[cell])
        if previous != elite_id:
            self._genotypes.pop(previous, None)
            self._cell_ids[cell] = elite_id
        if genotype is None:
            return
        self._genotypes[elite_id] = genotype
        limit = self._genotype_cache or self.info()["num_cells"]
        while len(self._genotypes) > limit:
            self._genotypes.popitem(last=False)

    def select(self, n: int, seed: int | None = None, genotypes: bool = True, uniforms=None) -> dict:
        """n elites chosen uniformly among the filled cells (seedable, or at the caller's `uniforms`: [n]
        float32 draws in [0, 1), `archive_store.archive.cells_at`): cells, ids, fitness, descriptors, metadata
        and, with `genotypes`, a [n, G] array (fetched only for elites not held here)."""
        request = {"n": int(n), "genotypes": genotypes}
        if seed is not None:
            request["seed"] = int(seed)
        if uniforms is not None:
            request["uniforms"] = np.asarray(uniforms, np.float32)
        if genotypes:
            request["known_ids"] = np.fromiter(self._genotypes, np.int64, len(self._genotypes))
        reply = self._call("Select", request)
        self._see(reply)
        if genotypes:
            rows = np.empty((len(reply["ids"]), self.info()["genotype_size"]), np.float32)
            fetched = np.zeros(len(rows), bool)
            fetched[reply["genotype_index"]] = True
            rows[reply["genotype_index"]] = reply["genotypes"]
            for i in np.flatnonzero(~fetched):
                rows[i] = self._genotypes[int(reply["ids"][i])]
            for i in reply["genotype_index"]:
                self._remember(int(reply["cells"][i]), int(reply["ids"][i]), rows[i])
            reply["genotypes"] = rows
            reply["genotypes_fetched"] = len(reply.pop("genotype_index"))
        return reply

    def _see(self, rows: dict) -> None:
        self.info()
        if len(rows["cells"]):
            np.maximum.at(self._thresholds, rows["cells"], rows["fitness"])
        for cell, elite_id in zip(rows["cells"], rows["ids"]):
            self._remember(int(cell), int(elite_id))

    def metrics(self) -> dict:
        """qd_score, coverage (% of cells), max_fitness, mean_fitness, num_elites, num_cells, seq."""
        return self._call("Metrics", {})

    def query(self, cells=None, nearest=None, k: int | None = None, top: int | None = None, box=None,
              genotypes: bool = False, limit: int | None = None) -> dict:
        """Elites by cell ids, the k nearest to a descriptor (`nearest=d, k=`), the `top` k by fitness, or in
        a descriptor `box=(low, high)`. Exactly one selector; genotypes only if asked. Each elite's `origin` is
        its name (`ga`, `pg`, `actor`, `init`), as the CLI prints it."""
        chosen = [x is not None for x in (cells, nearest, top, box)]
        if sum(chosen) != 1:
            raise ValueError("give exactly one of cells, nearest (with k), top or box")
        request: dict = {"genotypes": genotypes}
        if limit is not None:
            request["limit"] = int(limit)
        if cells is not None:
            request.update(by="cells", cells=np.asarray(cells, np.int64).reshape(-1))
        elif nearest is not None:
            request.update(by="nearest", descriptor=np.asarray(nearest, np.float32).reshape(-1), k=int(k or 1))
        elif top is not None:
            request.update(by="top", k=int(top))
        else:
            low, high = box
            request.update(by="box", low=np.asarray(low, np.float32).reshape(-1),
                           high=np.asarray(high, np.float32).reshape(-1))
        reply = self._call("Query", request)
        self._see(reply)
        return {**reply, "origin": origin_names(reply["origin"])}

    def snapshot(self) -> dict:
        """Ask the server to snapshot now (and compact its journal)."""
        return self._call("Snapshot", {}, timeout=max(self.timeout, 300.0))

    def watch(self, metrics_every_s: float = 5.0, timeout: float | None = None) -> Iterator[dict]:
        """Insert events and periodic metrics as they happen (a server-streaming call)."""
        rpc = self._channel.unary_stream(f"/{SERVICE}/Watch")
        for message in rpc(encode({"metrics_every_s": metrics_every_s}), timeout=timeout,
                           metadata=self._metadata):
            yield unpack_trusted(message)


def client_from_args(args) -> ArchiveClient:
    """An `ArchiveClient` for the archive-access flags (`services.common.arguments.add_archive_access`)."""
    from services.common.arguments import tls_from_args

    return ArchiveClient(args.archive, token=args.token, tls=tls_from_args(args))
