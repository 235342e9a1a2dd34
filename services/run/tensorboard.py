"""TensorBoard scalars of a run's metrics rows, in `RUN_DIR/tensorboard/` (`tensorboard --logdir RUN_DIR`).

Every numeric column of every row is a scalar `metrics/COLUMN`, its step the row's evaluations (so curves of
runs of any batch size line up). A thread of its own writes them, off the generation's path. A resumed run
first discards what the previous sessions wrote (TensorBoard's purge) and writes the metrics file's rows
again, so the event files always hold exactly the rows of `metrics.jsonl`.
"""

from __future__ import annotations

import math
import queue
import threading

from services.run import metrics as M
from services.run.run_dir import RunDirectory

TAG_PREFIX = "metrics/"


def scalars(row: dict) -> dict[str, float]:
    """The row's numeric, finite columns (lists, strings, None and NaN left out)."""
    return {k: float(v) for k, v in row.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}


class ScalarWriter:
    """`writer(row)` queues a metrics row; `close()` writes what is queued and closes the event file. A writer
    given `rewrite` (the rows a resume kept, possibly none) first hides every event written before it."""

    def __init__(self, log_dir: str, rewrite: list[dict] | None = None):
        from tensorboardX import SummaryWriter

        # purge_step=0: TensorBoard drops the earlier sessions' events, which `rewrite` replaces
        self._writer = SummaryWriter(log_dir, purge_step=None if rewrite is None else 0, flush_secs=5)
        self._queue: queue.Queue = queue.Queue()
        self._thread = threading.Thread(target=self._write, name="tensorboard", daemon=True)
        self._thread.start()
        for row in rewrite or ():
            self(row)

    def __call__(self, row: dict) -> None:
        self._queue.put(row)

    def _write(self) -> None:
        while (row := self._queue.get()) is not None:
            step = int(row[M.EVALUATIONS])
            for name, value in scalars(row).items():
                self._writer.add_scalar(TAG_PREFIX + name, value, global_step=step)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join()
        self._writer.close()


def run_writer(run: RunDirectory, resume: bool) -> ScalarWriter:
    """The writer of `run`'s `tensorboard/` folder; on a resume it rewrites the rows the metrics file kept."""
    return ScalarWriter(run.tensorboard, rewrite=run.rows() if resume else None)
