"""The processes a test starts: the CLI's command line, and stopping a process tree by its ids."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import psutil

UNBUFFERED = {**os.environ, "PYTHONUNBUFFERED": "1"}


def gacqd(*args: str) -> list[str]:
    """The command line of `gacqd ARGS` with this interpreter."""
    return [sys.executable, "-m", "services.cli", *args]


def wait_for_rows(proc: subprocess.Popen, run, rows: int, timeout: float = 600) -> None:
    """Wait until the run directory `run` (a RunDirectory) holds `rows` metrics rows, while `proc` runs."""
    deadline = time.monotonic() + timeout
    while len(run.rows()) < rows:
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() < deadline, "the run made no progress"
        time.sleep(0.02)


def run_then_kill(run, args: list[str], rows: int) -> list[dict]:
    """Start `gacqd run ARGS --run-dir RUN --quiet` (`run` a RunDirectory), SIGKILL its process tree once the run
    holds `rows` metrics rows, and return the rows it had."""
    proc = subprocess.Popen(gacqd("run", *args, "--run-dir", run.path, "--quiet"), env=UNBUFFERED,
                            start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    wait_for_rows(proc, run, rows)
    kill_tree(proc)  # the run's own processes (driver, Ray's, workers), by id
    return run.rows()


def resume(run) -> subprocess.CompletedProcess:
    """`gacqd resume RUN --quiet` to its end (`run` a RunDirectory)."""
    return subprocess.run(gacqd("resume", run.path, "--quiet"), env=UNBUFFERED, capture_output=True, text=True,
                          timeout=600)


def kill_tree(proc: subprocess.Popen) -> None:
    """SIGKILL a process this test started and all its descendants, by their ids, and wait for them."""
    tree = [proc.pid] + [c.pid for c in psutil.Process(proc.pid).children(recursive=True)]
    for pid in tree:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=30)
    alive = []
    for pid in tree:
        try:
            alive.append(psutil.Process(pid))
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(alive, timeout=30)
