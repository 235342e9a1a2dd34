"""A run directory: the files of one run.

    config.toml          the resolved config (`gacqd resume` reads it back)
    run.json             run id (it prefixes the archive's request ids), creation time, preset, task, and
                         `archive`: HOST:PORT of the remote archive service it uses (`--archive`; absent for
                         its embedded archive)
    metrics.jsonl/.csv   one row per generation (`services.run.metrics`)
    archive/             the embedded archive's store (snapshot + journal), unless the run used a remote one
    archive.address      while the run runs: HOST:PORT of its embedded archive service (`gacqd view` follows it),
                         the run's process id and host (a file a kill -9 left is known as stale)
    checkpoints/         checkpoint.msgpack (counters, the last row, the learner's networks, optimizers and key,
                         what the loop keeps) and replay-FIRST.msgpack: the learner's replay by increments, each
                         the rows appended from the FIRST-th on until a checkpoint (those it still holds)
    ledger/              pipeline sync: each generation's offspring, journaled before they are evaluated
                         (`services.run.ledger.Ledger`); the files a checkpoint covers are removed
    tensorboard/         the metrics rows as TensorBoard scalars (`tensorboard --logdir RUN_DIR`)
    transfers.json       per session that ran to its budget: its evaluations and the bytes each process moved
                         (host to device, device to host, in from another process: `learner.runtime.transfers`)
    plots/               curves and the archive picture, written when the run ends
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import shutil
import socket
import time
import tomllib
import uuid
from typing import Any

from archive_store.journal import atomic_write
from archive_store.serialization import pack, unpack_trusted
from services.common.config import RunConfig, load_toml, to_toml
from services.run.metrics import COLUMNS

CHECKPOINT = "checkpoint.msgpack"
ARCHIVE_ADDRESS = "archive.address"  # HOST:PORT of the run's embedded archive service while the run runs
SEGMENT_PREFIX = "replay-"  # replay-FIRST.msgpack: rows of the learner's replay from its FIRST append on


def default_run_dir(config: RunConfig) -> str:
    """runs/PRESET_TASK_sSEED_STAMP: where a run goes without --run-dir."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", f"{config.preset}_{config.task.name}_s{config.seed}_{stamp}")


class RunDirectoryError(Exception):
    """A folder that cannot be used as asked: not a run, already a run, or holding other files."""


class RunDirectory:
    """The files of one run; metrics rows are appended as each generation ends."""

    def __init__(self, path: str):
        self.path = os.path.abspath(path)
        self.config_file = os.path.join(self.path, "config.toml")
        self.run_json = os.path.join(self.path, "run.json")
        self.checkpoints = os.path.join(self.path, "checkpoints")
        self.plots = os.path.join(self.path, "plots")
        self.archive = os.path.join(self.path, "archive")
        self.metrics_jsonl = os.path.join(self.path, "metrics.jsonl")
        self.metrics_csv = os.path.join(self.path, "metrics.csv")
        self.archive_address = os.path.join(self.path, ARCHIVE_ADDRESS)
        self.tensorboard = os.path.join(self.path, "tensorboard")
        self.ledger = os.path.join(self.path, "ledger")
        self.transfers = os.path.join(self.path, "transfers.json")
        self._created = False  # `create` wrote here ...
        self._made_root: str | None = None  # ... in this new folder (None: in the path's own, empty, folder)

    @property
    def is_run(self) -> bool:
        return os.path.exists(os.path.join(self.path, "config.toml"))

    def check_new(self) -> None:
        """RunDirectoryError unless a new run can be made here (a new or empty folder where this user may
        write), writing nothing."""
        if self.is_run:
            raise RunDirectoryError(f"{self.path} already holds a run: resume it with `gacqd resume {self.path}` "
                                    "or choose another --run-dir")
        if os.path.isdir(self.path) and os.listdir(self.path):
            raise RunDirectoryError(f"{self.path} is not empty and holds no run: give a new or empty folder as "
                                    "--run-dir (a run writes several files and folders there)")
        if os.path.exists(self.path) and not os.path.isdir(self.path):
            raise RunDirectoryError(f"{self.path} is a file, not a folder: give a new or empty folder as --run-dir")
        missing = self._topmost_missing()
        parent = os.path.dirname(missing) if missing else self.path
        if not os.path.isdir(parent) or not os.access(parent, os.W_OK | os.X_OK):
            raise RunDirectoryError(f"cannot write in {parent}: give a --run-dir where this user can make folders")

    def create(self, config: RunConfig) -> dict:
        """Make the run's folders and first files. Refuses a folder that holds a run or any other file."""
        self.check_new()
        self._created, self._made_root = True, self._topmost_missing()
        for d in (self.path, self.checkpoints, self.plots):
            os.makedirs(d, exist_ok=True)
        atomic_write(os.path.join(self.path, "config.toml"), to_toml(config).encode())
        info = {"run_id": uuid.uuid4().hex, "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "preset": config.preset, "task": config.task.name}
        atomic_write(os.path.join(self.path, "run.json"), json.dumps(info, indent=2).encode())
        self.write_rows([])
        return info

    def _topmost_missing(self) -> str | None:
        """The topmost folder of the run's path that does not exist yet (None: the path exists)."""
        path, missing = self.path, None
        while not os.path.exists(path):
            missing, path = path, os.path.dirname(path)
        return missing

    def remove_created(self) -> None:
        """Remove what `create` made, so a run that failed to start leaves nothing that looks like a run: the
        folders it made, or (where the run's folder was there before, empty) what it wrote in it."""
        if not self._created:
            return
        if self._made_root is not None:
            shutil.rmtree(self._made_root, ignore_errors=True)
        elif os.path.isdir(self.path):
            for name in os.listdir(self.path):
                target = os.path.join(self.path, name)
                shutil.rmtree(target, ignore_errors=True) if os.path.isdir(target) else os.remove(target)
        self._created = False

    def open(self) -> tuple[RunConfig, dict]:
        """The run's config and run.json; RunDirectoryError where the folder holds no run."""
        if os.path.exists(self.path) and not os.path.isdir(self.path):
            raise RunDirectoryError(f"{self.path} is a file, not a run's folder: give the folder of a run "
                                    "(`gacqd run --run-dir`)")
        if not os.path.isdir(self.path):
            raise RunDirectoryError(f"{self.path} does not exist: give the folder of a run (`gacqd run --run-dir`)")
        if not self.is_run:
            raise RunDirectoryError(f"{self.path} is not a run directory (no config.toml)")
        with open(os.path.join(self.path, "run.json")) as f:
            return load_toml(os.path.join(self.path, "config.toml")), json.load(f)

    def write_config(self, config: RunConfig) -> None:
        """Replace the run's config (a resume that extends its budget)."""
        atomic_write(os.path.join(self.path, "config.toml"), to_toml(config).encode())

    def rows(self) -> list[dict]:
        """The metrics rows ([] before the first); a ValueError names the line that is not a row."""
        if not os.path.exists(self.metrics_jsonl):
            return []
        return [row for _, row in self.numbered_rows()]

    def numbered_rows(self) -> list[tuple[int, dict]]:
        """The metrics rows with their line numbers in metrics.jsonl (blank lines passed over); a ValueError
        names the file (missing) or the line (not a JSON object) as `FILE:LINE: what is wrong`."""
        try:
            with open(self.metrics_jsonl, encoding="utf-8") as f:
                lines = f.read().splitlines()
        except FileNotFoundError:
            raise ValueError(f"{self.metrics_jsonl}: missing (the run recorded no metrics)") from None
        rows = []
        for number, line in enumerate(lines, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except json.JSONDecodeError as err:
                raise ValueError(f"{self.metrics_jsonl}:{number}: not valid JSON ({err.msg} at column "
                                 f"{err.colno})") from None
            if not isinstance(row, dict):
                raise ValueError(f"{self.metrics_jsonl}:{number}: expected a JSON object, got {type(row).__name__}")
            rows.append((number, row))
        return rows

    def info(self) -> dict:
        """run.json: the run's id, creation time, preset, task and (where it uses one) remote archive service."""
        with open(self.run_json) as f:
            return json.load(f)

    def record_archive(self, address: str | None) -> None:
        """Record in run.json the remote archive service a session of the run uses (`--archive HOST:PORT`), or
        None where it uses its embedded one (RUN_DIR/archive/): `gacqd view RUN_DIR` says where the elites are."""
        info = self.info()
        if info.get("archive") != address:
            info = {k: v for k, v in info.items() if k != "archive"} | ({"archive": address} if address else {})
            atomic_write(self.run_json, json.dumps(info, indent=2).encode())

    @property
    def remote_archive(self) -> str | None:
        """HOST:PORT of the remote archive service the run last used (run.json); None: its embedded one."""
        return self.info().get("archive")

    @property
    def has_archive(self) -> bool:
        """Whether the store of the run's embedded archive is on disk (RUN_DIR/archive/)."""
        from archive_store.store import ArchiveStore

        return ArchiveStore.exists(self.archive)

    def config_text(self) -> str:
        """config.toml as written."""
        with open(self.config_file, encoding="utf-8") as f:
            return f.read()

    def config_table(self) -> dict:
        """config.toml as a TOML table, unchecked (`open` reads it as a `RunConfig`); a ValueError names the
        file and what is wrong with it."""
        try:
            with open(self.config_file, "rb") as f:
                return tomllib.load(f)
        except FileNotFoundError:
            raise ValueError(f"{self.config_file}: missing (not a run directory?)") from None
        except tomllib.TOMLDecodeError as err:
            raise ValueError(f"{self.config_file}: not valid TOML: {err}") from None

    def live_archive_address(self) -> str | None:
        """HOST:PORT of the run's embedded archive service while the run runs (None: no such service, or the file a
        run killed with SIGKILL left behind, its process gone from this machine)."""
        try:
            with open(self.archive_address) as f:
                address, pid, host = (f.read().split() + ["", "", ""])[:3]
        except FileNotFoundError:
            return None
        if pid.isdigit() and host == socket.gethostname() and not _alive(int(pid)):
            return None
        return address or None

    def write_archive_address(self, address: str) -> None:
        """Say where the run's embedded archive service listens, for `gacqd view RUN_DIR`, while the run runs: with
        the process id and host of the run, so a file left by a killed run is known as stale."""
        atomic_write(self.archive_address, f"{address}\n{os.getpid()}\n{socket.gethostname()}\n".encode())

    def remove_archive_address(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.remove(self.archive_address)

    def write_rows(self, rows: list[dict]) -> None:
        """Rewrite both metrics files with exactly `rows` (used on create and on resume)."""
        atomic_write(self.metrics_jsonl, "".join(json.dumps(r) + "\n" for r in rows).encode())
        with open(self.metrics_csv + ".tmp", "w", newline="") as f:
            writer = csv.DictWriter(f, COLUMNS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(rows)
        os.replace(self.metrics_csv + ".tmp", self.metrics_csv)

    def append_row(self, row: dict) -> None:
        with open(self.metrics_jsonl, "a") as f:
            f.write(json.dumps(row) + "\n")
        with open(self.metrics_csv, "a", newline="") as f:
            csv.DictWriter(f, COLUMNS, extrasaction="ignore").writerow(row)

    def add_transfers(self, evaluations: int, processes: list[dict]) -> None:
        """Record a session's bytes moved, per process, beside the evaluations it made."""
        sessions = []
        if os.path.exists(self.transfers):
            with open(self.transfers) as f:
                sessions = json.load(f)["sessions"]
        sessions.append({"evaluations": int(evaluations), "processes": processes})
        atomic_write(self.transfers, json.dumps({"sessions": sessions}, indent=2).encode())

    # ---- checkpoints -------------------------------------------------------------------------------

    def save_checkpoint(self, checkpoint: dict, replay_rows: Any | None = None) -> None:
        """The checkpoint, and before it `replay_rows` (a `Batch` of host arrays): the rows the learner's replay
        took since the checkpoint before, the last of the `checkpoint["transitions"]` ever appended, in a segment
        file of their own. Segments no longer needed go once the checkpoint is written: those whose rows the
        buffer has overwritten since (`checkpoint["replay_capacity"]` rows back), and any a checkpoint killed in
        its writing left after its own, which `load_checkpoint` passes over."""
        total = checkpoint.get("transitions", 0)
        if replay_rows is not None and len(replay_rows.rewards):
            first = total - len(replay_rows.rewards)
            atomic_write(self._segment_path(first), pack({"first": first, "leaves": _leaves(replay_rows)}))
        atomic_write(os.path.join(self.checkpoints, CHECKPOINT), pack(checkpoint))
        capacity = checkpoint.get("replay_capacity", 0)
        segments = self._segments()
        for (first, path), following in zip(segments, [f for f, _ in segments[1:]] + [None]):
            overwritten = following is not None and following <= total - capacity  # a later one starts early enough
            if first >= total or overwritten:
                os.remove(path)

    def checkpoint_counters(self) -> dict | None:
        """The last checkpoint's generations, evaluations and elapsed seconds (where a resume continues from),
        read without its networks' arrays being used; None without a checkpoint."""
        checkpoint = self._read_checkpoint()
        return None if checkpoint is None else {k: checkpoint[k] for k in ("generation", "evaluations", "elapsed")}

    def _read_checkpoint(self) -> dict | None:
        path = os.path.join(self.checkpoints, CHECKPOINT)
        if not os.path.exists(path):
            return None
        with open(path, "rb") as f:
            return unpack_trusted(f.read())

    def load_checkpoint(self) -> tuple[dict | None, Any | None]:
        """The last checkpoint and the learner's replay buffer at it (a `ReplayState` of host arrays, rebuilt from
        the segments: `learner.replay.ring_from_rows`); None for either missing (no checkpoint; no transitions)."""
        checkpoint = self._read_checkpoint()
        total = 0 if checkpoint is None else checkpoint.get("transitions", 0)
        if not total:
            return checkpoint, None
        from learner.replay import Batch, ring_from_rows

        capacity, segments = checkpoint["replay_capacity"], []
        low, covered = max(total - capacity, 0), total  # it holds appends [low, total); segments read: [covered, ...)
        for first, path in reversed([s for s in self._segments() if s[0] < total]):
            if covered <= low:
                break
            with open(path, "rb") as f:
                rows = Batch(*unpack_trusted(f.read())["leaves"])
            if first + len(rows.rewards) < covered:
                break  # a gap
            segments.insert(0, (first, rows))
            covered = first
        if covered > low:
            raise ValueError(f"{self.checkpoints}: the replay segments do not hold the checkpoint's last "
                             f"{total - low:,} transitions (appends {low:,} to {total:,}): the run's folder is "
                             "incomplete")
        return checkpoint, ring_from_rows(segments, total, capacity)

    def _segment_path(self, first: int) -> str:
        return os.path.join(self.checkpoints, f"{SEGMENT_PREFIX}{first:015d}.msgpack")

    def _segments(self) -> list[tuple[int, str]]:
        """(index of the first row, path) of the replay segments, in order."""
        names = (n for n in os.listdir(self.checkpoints) if n.startswith(SEGMENT_PREFIX) and n.endswith(".msgpack"))
        return sorted((int(n[len(SEGMENT_PREFIX):-len(".msgpack")]), os.path.join(self.checkpoints, n)) for n in names)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def _leaves(tree) -> list:
    import jax  # here: the run directory is read (by the checks before a run, by compare) without JAX

    return jax.tree.leaves(tree)
