"""Fault injection for tests: `GACQD_KILL_AT=POINT:GENERATION` makes the run's process SIGKILL itself at the
named point of that generation, so a test can land a kill -9 in one exact window (none set: nothing happens).

    ledger-appended   a generation's report is in the ledger, and not yet posted to the archive service
"""

from __future__ import annotations

import os
import signal

KILL_AT_ENV = "GACQD_KILL_AT"


def point(name: str, generation: int) -> None:
    """Die here if $GACQD_KILL_AT names this point and generation."""
    if os.environ.get(KILL_AT_ENV) == f"{name}:{generation}":
        os.kill(os.getpid(), signal.SIGKILL)
