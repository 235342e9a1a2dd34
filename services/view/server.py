"""`gacqd view`: a live page of a run and its archive, served on 127.0.0.1 by default.

    GET /               the page (static/index.html, view.js, view.css; plotly.min.js from the plotly package:
                        nothing is fetched from the network)
    GET /api/state      everything the page shows, as JSON: the source, the run's config and metrics rows, the
                        archive's tessellation and elites, its metrics, the remote archive service the run used
                        (`remote_archive`), and the names of the phases, origins, operators and curves (`names`)
    GET /api/events     a Server-Sent Events stream of what changes: `rows` (new metrics rows), `elites` (the
                        cells an insert changed, with the archive's metrics), `metrics` (the first report, and
                        after an insert that changed no cell; periodic reports of an unchanged archive are not sent)

The archive comes from an archive service's Watch stream (`--archive`, or a running run's embedded archive,
whose address the run writes to `RUN_DIR/archive.address`): each insert event names the cells it changed,
which are then queried. Without a service (a finished run) the store is read from disk once. A run's
metrics rows come from `metrics.jsonl`, read as the operating system reports it written (watchfiles), not
by polling.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import os
import sys
import threading

import numpy as np
from aiohttp import web

from archive_store.archive import ORIGINS, origin_codes
from archive_store.serialization import jsonable
from services.run import metrics as M

STATIC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")
# what the page draws by name, as the metrics rows and the archive name them (GET /api/state's `names`)
NAMES = {"phases": list(M.PHASES), "origins": list(ORIGINS), "operators": list(M.OPERATORS), "curves": list(M.CURVES)}
log = logging.getLogger("gacqd.view")
SERIES_LENGTH = 10_000


def elites_of(rows: dict) -> dict:
    """The page's columns of elite rows (as `Archive.rows` or a service's Query gives them)."""
    return {"cells": rows["cells"], "fitness": rows["fitness"], "descriptors": rows["descriptors"],
            "origin": origin_codes(rows["origin"], len(rows["cells"])), "generation": rows["generation"],
            "ids": rows["ids"]}


def tessellation_of(info: dict) -> dict:
    """Where the page draws each cell: CVT centroids, or a grid's bins (their centres), with the bounds."""
    t = info["tessellation"]
    low, high = info["descriptor_bounds"]
    out = {"kind": t["kind"], "num_cells": info["num_cells"], "descriptor_size": info["descriptor_size"],
           "low": low, "high": high}
    if t["kind"] == "cvt":
        out["centres"] = np.asarray(t["centroids"], np.float64)
    else:
        per = [int(c) for c in t["cells_per_dim"]]
        index = np.stack(np.unravel_index(np.arange(int(np.prod(per))), per), axis=1)  # row-major, as cells
        width = (np.asarray(high) - np.asarray(low)) / np.asarray(per)
        out["centres"] = np.asarray(low) + (index + 0.5) * width
        out["cells_per_dim"] = per
    return out


class Source:
    """What a view shows and how it learns of changes: `state()` once, then `follow(publish)`."""

    label = ""
    notice: str | None = None  # a line for the command line (stderr) once the view listens, where one is due

    def state(self) -> dict:
        raise NotImplementedError

    async def follow(self, publish) -> None:
        raise NotImplementedError


class ArchiveFeed:
    """An archive service's elites and metrics, kept up to date by its Watch stream (read in a thread)."""

    def __init__(self, client, playback: str):
        self.client, self.playback = client, playback
        self.info = client.info()
        # what the stream reported (the latest SERIES_LENGTH), for a page without metrics rows
        self.metrics_series: collections.deque[dict] = collections.deque(maxlen=SERIES_LENGTH)

    def state(self) -> dict:
        low, high = self.info["descriptor_bounds"]
        return {"tessellation": tessellation_of(self.info), "task": self.info.get("task"),
                "origins": self.info["origins"], "elites": elites_of(self.client.query(box=(low, high))),
                "metrics": self.client.metrics(), "metrics_series": list(self.metrics_series),
                "playback": self.playback}

    async def follow(self, publish) -> None:
        """Publish `elites` (the cells an insert changed, queried) and `metrics` until the stream ends."""
        loop = asyncio.get_running_loop()
        events: asyncio.Queue = asyncio.Queue()

        def stream():
            try:
                for event in self.client.watch(metrics_every_s=2.0):
                    loop.call_soon_threadsafe(events.put_nowait, event)
                error = "the service ended the stream"
            except Exception as err:  # noqa: BLE001 - the stream ends with the service (or `close`)
                error = str(err)
            loop.call_soon_threadsafe(events.put_nowait, {"event": "closed", "error": error})

        threading.Thread(target=stream, daemon=True, name="archive-watch").start()
        seq = None  # the last insert heard of: each insert's seq is one more, so a gap is an event lost
        while (event := await events.get())["event"] != "closed":
            if event["event"] == "metrics" and event["seq"] == seq:
                continue  # the periodic report of what was last published: nothing changed (no insert since)
            metrics = {k: v for k, v in event.items() if k not in ("event", "cells")}
            self.metrics_series.append(metrics)
            gap = seq is not None and event["seq"] > seq + (event["event"] == "insert")
            seq = event["seq"] if seq is None else max(seq, event["seq"])
            if gap:  # a watcher that falls behind loses its oldest events: the page loads everything again
                await publish("reset", {})
            elif event["event"] == "insert" and len(event["cells"]):
                rows = await asyncio.to_thread(self.client.query, cells=event["cells"])
                await publish("elites", {"elites": elites_of(rows), "metrics": metrics})
            else:
                await publish("metrics", {"metrics": metrics})
        log.info("archive stream closed: %s", event["error"])

    def close(self) -> None:
        self.client.close()  # ends the stream's thread


def live_archive(run) -> tuple[object, str] | tuple[None, None]:
    """A client of the run's embedded archive service while the run runs (its address file), or (None, None)."""
    from services.archive.client import ArchiveClient

    address = run.live_archive_address()
    if address is None:
        return None, None
    client = ArchiveClient(address, timeout=5.0, retries=0)
    try:
        client.info()
    except Exception:  # noqa: BLE001 - a run killed without cleaning up: its address no longer answers
        client.close()
        return None, None
    return client, address


class RunSource(Source):
    """A run directory: its config and metrics rows, and its archive. The archive is the service given (a run
    against a remote archive), else the run's embedded service while the run runs (followed as the run starts
    and stops: its address file comes and goes), else the store on disk."""

    def __init__(self, run_dir: str, archive=None, playback: str | None = None):
        from services.run.run_dir import RunDirectory

        self.run = RunDirectory(run_dir)
        self.run.open()
        self.label = self.run.path
        self.playback = playback or f"gacqd playback {self.run.path}"
        self.given = archive is not None
        self.feed = ArchiveFeed(archive, self.playback) if archive is not None else self._live_feed()
        self.remote = self.run.remote_archive  # the service the run used, where it used a remote one
        if self.remote and not self.given:
            self.notice = (f"this run used the archive service at {self.remote}: its elites are there, not in "
                           f"{self.run.path}; give --archive {self.remote} (with its --token / --tls) to see them")

    def _live_feed(self) -> ArchiveFeed | None:
        client, _ = live_archive(self.run)
        return ArchiveFeed(client, self.playback) if client is not None else None

    def state(self) -> dict:
        state = {"kind": "run", "label": self.label, "config": self.run.config_text(), "rows": self.run.rows(),
                 "remote_archive": self.remote}
        feed = self.feed
        if feed is not None:
            state["archive"] = feed.state()
        elif self.run.has_archive:
            from archive_store.store import read_store

            archive, info, _ = read_store(self.run.archive)
            description = archive.description()
            state["archive"] = {"tessellation": tessellation_of(description), "task": info.get("task"),
                                "origins": description["origins"], "metrics": archive.metrics(),
                                "elites": elites_of(archive.rows(archive.filled_cells)), "metrics_series": [],
                                "playback": self.playback}
        return state

    async def follow(self, publish) -> None:
        """Publish new metrics rows as the run writes them, and the archive's changes; `reset` (the page loads
        the state again) when a resume rewrites the rows or the run's embedded service starts or stops."""
        import watchfiles

        watched = {self.run.metrics_jsonl, self.run.archive_address}
        feed_task = self._start(self.feed, publish)
        seen = len(self.run.rows())
        try:
            async for changes in watchfiles.awatch(self.run.path, recursive=False,
                                                   watch_filter=lambda _, path: path in watched):
                paths = {path for _, path in changes}
                if self.run.archive_address in paths and not self.given:
                    await self._switch(feed_task, reconnect=True)
                    feed_task = self._start(self.feed, publish)
                    seen = len(self.run.rows())
                    await publish("reset", {})
                    continue
                rows = self.run.rows()
                if len(rows) < seen:  # a resume rewrote the file: the page starts over
                    await publish("reset", {})
                elif len(rows) > seen:
                    await publish("rows", {"rows": rows[seen:]})
                seen = len(rows)
        finally:
            await self._switch(feed_task, reconnect=False)

    def _start(self, feed: ArchiveFeed | None, publish) -> asyncio.Task | None:
        return asyncio.create_task(feed.follow(publish)) if feed is not None else None

    async def _switch(self, feed_task: asyncio.Task | None, reconnect: bool) -> None:
        """Stop following the current feed; with `reconnect`, take the run's live service if one answers now."""
        if feed_task is not None:
            feed_task.cancel()
        if self.feed is not None and not self.given:
            self.feed.close()
            self.feed = None
        if reconnect:
            self.feed = await asyncio.to_thread(self._live_feed)


class ServiceSource(Source):
    """An archive service alone (`gacqd view --archive HOST:PORT`)."""

    def __init__(self, client, address: str, playback: str):
        self.label = address
        self.feed = ArchiveFeed(client, playback)

    def state(self) -> dict:
        return {"kind": "archive", "label": self.label, "config": None, "rows": [], "archive": self.feed.state()}

    async def follow(self, publish) -> None:
        await self.feed.follow(publish)
        await publish("closed", {})


class View:
    """The aiohttp application of a source: the page, its state and its event stream."""

    def __init__(self, source: Source, token: str | None = None):
        self.source, self.token = source, token
        self.listeners: set[asyncio.Queue] = set()
        self.app = web.Application(middlewares=[self._auth])
        self.app.router.add_get("/", self._index)
        self.app.router.add_get("/api/state", self._state)
        self.app.router.add_get("/api/events", self._events)
        self.app.router.add_get("/static/plotly.min.js", self._plotly)
        self.app.router.add_static("/static/", STATIC)
        self.app.on_startup.append(self._start)
        self.app.on_cleanup.append(self._stop)

    @web.middleware
    async def _auth(self, request: web.Request, handler):
        if self.token is not None and request.query.get("token") != self.token \
                and request.cookies.get("gacqd_view") != self.token:
            raise web.HTTPUnauthorized(text="this view needs its token: open it as /?token=TOKEN")
        response = await handler(request)
        if self.token is not None and request.query.get("token") == self.token:
            response.set_cookie("gacqd_view", self.token, httponly=True, samesite="Strict")
        return response

    async def _start(self, app) -> None:
        self.follower = asyncio.create_task(self.source.follow(self.publish))

    async def _stop(self, app) -> None:
        self.follower.cancel()

    async def publish(self, kind: str, payload: dict) -> None:
        message = f"event: {kind}\ndata: {json.dumps(jsonable(payload))}\n\n".encode()
        for queue in list(self.listeners):
            queue.put_nowait(message)

    async def _index(self, request: web.Request) -> web.FileResponse:
        return web.FileResponse(os.path.join(STATIC, "index.html"))

    async def _plotly(self, request: web.Request) -> web.FileResponse:
        import plotly

        return web.FileResponse(os.path.join(os.path.dirname(plotly.__file__), "package_data", "plotly.min.js"))

    async def _state(self, request: web.Request) -> web.Response:
        state = await asyncio.to_thread(self.source.state)
        return web.json_response(jsonable({**state, "names": NAMES}))

    async def _events(self, request: web.Request) -> web.StreamResponse:
        response = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache"})
        queue: asyncio.Queue = asyncio.Queue()
        self.listeners.add(queue)  # before the page sees the stream open (and loads the state): no event is lost
        try:
            await response.prepare(request)
            await response.write(b": connected\n\n")
            while True:
                try:
                    message = await asyncio.wait_for(queue.get(), timeout=15)
                except TimeoutError:
                    message = b": keep-alive\n\n"
                await response.write(message)
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self.listeners.discard(queue)
        return response


def serve(source: Source, host: str, port: int, token: str | None = None, ssl_context=None, ready=None) -> None:
    """Serve the view until interrupted; `ready(url)` is called once it listens, and the source's `notice`
    (where it has one) is then printed on stderr."""

    async def main():
        runner = web.AppRunner(View(source, token).app)
        await runner.setup()
        site = web.TCPSite(runner, host, port, ssl_context=ssl_context)
        await site.start()
        bound = runner.addresses[0][1]
        scheme = "https" if ssl_context else "http"
        url = f"{scheme}://{host}:{bound}/" + (f"?token={token}" if token else "")
        if ready:
            ready(url)
        if source.notice:
            print(f"gacqd view: {source.notice}", file=sys.stderr, flush=True)
        try:
            await asyncio.Event().wait()
        finally:
            await runner.cleanup()

    asyncio.run(main())
