"""The view's sources without a browser: what `gacqd view RUN_DIR` says of a run that used a remote archive
service, and which of an archive service's Watch events reach the page."""

from __future__ import annotations

import asyncio
import queue
import subprocess
import threading
import time

import numpy as np
from processes import gacqd, kill_tree

from services.common import config as cfg
from services.run import metrics as M
from services.run.run_dir import RunDirectory
from services.view import server as V

REMOTE = "10.1.2.3:50051"


def test_the_view_of_a_run_that_used_a_remote_archive_names_it_on_stderr(tmp_path):
    run = RunDirectory(str(tmp_path / "run"))
    run.create(cfg.resolve("map-elites", []))
    run.record_archive(REMOTE)  # what a session with `--archive REMOTE` records
    source = V.RunSource(run.path)
    assert f"--archive {REMOTE}" in source.notice
    assert source.state()["remote_archive"] == REMOTE and "archive" not in source.state()
    proc = subprocess.Popen(gacqd("view", run.path, "--port", "0"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    heard: queue.Queue = queue.Queue()
    threading.Thread(target=lambda: [heard.put(line) for line in proc.stderr], daemon=True).start()
    try:
        lines, deadline = [], time.monotonic() + 60
        while not any(REMOTE in line for line in lines) and time.monotonic() < deadline:
            try:
                lines.append(heard.get(timeout=1))
            except queue.Empty:
                assert proc.poll() is None, "".join(lines)
        said = [line for line in lines if REMOTE in line]
        assert len(said) == 1 and f"give --archive {REMOTE}" in said[0], "".join(lines)
    finally:
        kill_tree(proc)
    run.record_archive(None)  # a later session on its embedded archive
    assert run.remote_archive is None and V.RunSource(run.path).notice is None


class FakeClient:
    """The Watch stream of an archive service while a run starts: the same report every 2 s, then an insert."""

    def __init__(self, events: list[dict]):
        self.events = events

    def info(self) -> dict:
        return {}

    def watch(self, metrics_every_s: float):
        yield from self.events

    def query(self, cells):
        n = len(cells)
        return {"cells": cells, "fitness": np.zeros(n), "descriptors": np.zeros((n, 2)),
                "origin": np.zeros(n, np.uint8), "generation": np.zeros(n), "ids": np.arange(n)}


def test_the_feed_passes_on_no_report_of_an_unchanged_archive():
    report = {"event": "metrics", "seq": 0, "qd_score": 0.0, "num_elites": 0}
    insert = {"event": "insert", "seq": 1, "cells": np.array([3]), "qd_score": 1.0, "num_elites": 1}
    after = {**insert, "event": "metrics"}
    del after["cells"]
    feed = V.ArchiveFeed(FakeClient([report, report, report, insert, after, after]), playback="")
    published = []

    async def publish(kind, payload):
        published.append((kind, payload.get("metrics", {}).get("seq")))

    asyncio.run(feed.follow(publish))
    assert published == [("metrics", 0), ("elites", 1)]
    assert [m["seq"] for m in feed.metrics_series] == [0, 1]


def test_the_page_draws_by_the_names_the_server_sends():
    """view.js names no phase, origin or curve itself: they come with the state, from where they are defined."""
    assert V.NAMES == {"phases": list(M.PHASES), "origins": ["init", "ga", "pg", "actor"],
                       "operators": list(M.OPERATORS), "curves": list(M.CURVES)}
    with open(f"{V.STATIC}/view.js") as f:
        script = f.read()
    for name in (*M.PHASES, *M.CURVES, "init", "ga", "pg", "actor"):
        assert f'"{name}"' not in script, name
