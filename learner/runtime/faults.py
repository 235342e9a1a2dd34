"""Fault injection for tests: `GACQD_KILL_AT=POINT:N` makes the process that reaches the named point with that
number SIGKILL itself, so a test can land a kill -9 in one exact window (none set: nothing happens). With
`GACQD_KILL_ONCE=FILE` it fires only where FILE does not exist yet, and makes it first: a process Ray restarts
(a learner, an evaluator worker) then passes the point the second time.

    inserted       the run: generation N's insert applied by the archive service, its checkpoint not written
    checkpointed   the run: the checkpoint of N generations written, what follows it (posts, row) not done
    train          the learner service: its N-th train() call (1-based) in this process, before it trains
    rollout        an evaluator worker: its N-th evaluate() call in this process, before it rolls out
"""

from __future__ import annotations

import os
import signal

KILL_AT_ENV = "GACQD_KILL_AT"
KILL_ONCE_ENV = "GACQD_KILL_ONCE"


def point(name: str, number: int) -> None:
    """Die here if $GACQD_KILL_AT names this point and number (and $GACQD_KILL_ONCE, if set, is not there yet)."""
    if os.environ.get(KILL_AT_ENV) != f"{name}:{number}":
        return
    once = os.environ.get(KILL_ONCE_ENV)
    if once:
        try:
            os.close(os.open(once, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        except FileExistsError:
            return
    os.kill(os.getpid(), signal.SIGKILL)
