"""GAC-QD from Python: a config from a preset, a run to a budget, its archive and metrics back as arrays.

    from services import api

    config = api.config("pga-me-td3", task="ant_uni", overrides={"task.episode_length": 100, "batch_size": 32})
    run = api.run(config, generations=5)            # or evaluations=..., time_limit="10m"; blocks until done
    elites = run.archive()                           # {"fitness": [n], "descriptors": [n, d], ...} numpy arrays
    table = run.archive(return_type="pandas")       # one row per elite (pandas, where installed)
    curves = run.metrics(return_type="pandas")      # one row per generation: metrics.jsonl
    more = api.resume(run.path, generations=10)     # the same run, continued to a larger budget
    api.open_run("runs/RUN_DIR").archive()          # any run folder, finished or live

`gacqd run` and `gacqd resume` are these functions with a command line around them. The returns follow pyribs'
`archive.data(return_type=...)`: a dict of numpy arrays by default, a `pandas.DataFrame` on request.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from services.common import config as cfg
from services.common.config import DEFAULT_PRESET, RunConfig

RETURN_TYPES = ("dict", "pandas")


def config(preset: str = DEFAULT_PRESET, task: str | None = None,
           overrides: Mapping[str, Any] | Sequence[str] = ()) -> RunConfig:
    """A preset's config (`gacqd run --list-presets`), with `task` and each override (a dotted key and its value,
    as `--set key=value` takes them; `{"batch_size": 32}` or `["batch_size=32"]`). A bad key or value raises
    `ConfigError` naming it."""
    if isinstance(overrides, Mapping):
        overrides = [f"{key}={_as_toml(value)}" for key, value in overrides.items()]
    return cfg.resolve(preset, list(overrides), task=task)


def _as_toml(value: Any) -> str:
    """A Python value as `--set` text: `True` as `true`, a list as a TOML array, anything else as written."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return json.dumps(list(value))
    return str(value)


def _with_budget(config: RunConfig, generations: int | None, evaluations: int | None,
                 time_limit: str | None) -> RunConfig:
    """The budget's limits given; `generations` without `evaluations` is exactly that many generations (the
    evaluation budget lifted), as `--generations` is."""
    if generations is not None and evaluations is None:
        evaluations = 0
    for key, value in (("generations", generations), ("evaluations", evaluations), ("time_limit", time_limit)):
        if value is not None:
            config = cfg.override(config, f"budget.{key}", _as_toml(value))
    return config


def run(config: RunConfig, run_dir: str | None = None, *, generations: int | None = None,
        evaluations: int | None = None, time_limit: str | None = None, address: str | None = None,
        archive: str | None = None, token: str | None = None, tls: bool | str | None = None,
        quiet: bool = True, on_start: Callable[[RunConfig, str], None] | None = None) -> Run:
    """Run `config` to its budget (`generations`, `evaluations`, `time_limit` override the config's; the first
    reached stops it) in `run_dir` (default: `runs/PRESET_TASK_sSEED_TIME`), on the local default unless given a
    Ray `address` or an `archive` service; returns the finished `Run`. A refusal (a bad config, a run folder in
    use, an unreachable address) raises before anything starts; Ctrl-C checkpoints first (`resume` goes on).
    `quiet=False` shows the live progress line on a terminal; `on_start(config, run_dir)` is called once the checks
    passed."""
    from services.run.pipelines import resolve
    from services.run.run_dir import default_run_dir
    from services.run.session import Session

    config = resolve(_with_budget(config, generations, evaluations, time_limit), address)
    run_dir = run_dir or default_run_dir(config)
    session = Session(config, run_dir, address=address, archive=archive, token=token, tls=tls, quiet=quiet)
    if on_start is not None:
        on_start(config, run_dir)
    return Run(run_dir, session.execute())


def resume(run_dir: str, *, generations: int | None = None, evaluations: int | None = None,
           time_limit: str | None = None, address: str | None = None, archive: str | None = None,
           token: str | None = None, tls: bool | str | None = None, quiet: bool = True,
           on_start: Callable[[RunConfig, str], None] | None = None) -> Run:
    """Continue the run in `run_dir` from its last checkpoint with its own config, to a budget made larger by
    `generations`, `evaluations` or `time_limit` (kept in its config.toml); returns the finished `Run`."""
    from services.run.run_dir import RunDirectory
    from services.run.session import Session

    folder = RunDirectory(run_dir)
    stored, _ = folder.open()
    config = _with_budget(stored, generations, evaluations, time_limit)
    session = Session(config, run_dir, resume=True, address=address, archive=archive, token=token, tls=tls,
                      quiet=quiet)
    if config != stored:
        folder.write_config(config)
    if on_start is not None:
        on_start(config, run_dir)
    return Run(run_dir, session.execute())


def open_run(run_dir: str) -> Run:
    """The run in `run_dir` (finished, stopped or still running), to read; `RunDirectoryError` if it is none."""
    from services.run.run_dir import RunDirectory

    RunDirectory(run_dir).open()
    return Run(run_dir)


class Run:
    """A run folder's results. `summary` is what the run that returned it ended with (None from `open_run`):
    stopped_by, generations, evaluations, the final QD-score, coverage and max fitness, the metrics file and plots."""

    def __init__(self, path: str, summary: dict | None = None):
        from services.run.run_dir import RunDirectory

        self.folder = RunDirectory(path)
        self.path, self.summary = self.folder.path, summary

    def __repr__(self) -> str:
        return f"Run({self.path!r})"

    @property
    def config(self) -> RunConfig:
        return self.folder.open()[0]

    def archive(self, return_type: str = "dict", genotypes: bool = False):
        """Every elite of the run's archive, read from its folder (as its last insert left it): cells, ids,
        fitness, descriptors [n, d], origin (names: ga, pg, actor, init), generation, parents [n, 2],
        inserted_at, eval_key [n, 2] and eval_slot [n, 2], with genotypes [n, G] if asked; as numpy arrays, or
        with `return_type="pandas"` a DataFrame of one row per elite (descriptors as d0, d1, ...; genotypes as
        g0, g1, ...)."""
        _check_return_type(return_type)
        from archive_store.archive import origin_names, table_of
        from archive_store.store import read_store

        remote = self.folder.remote_archive
        if remote:
            raise ValueError(f"{self.path} used the archive service at {remote}: read it there "
                             "(services.archive.client.ArchiveClient(address, token).query(...))")
        archive, _, _ = read_store(self.folder.archive)
        rows = archive.rows(archive.filled_cells, genotypes=genotypes)
        if return_type == "dict":
            return {**rows, "origin": origin_names(rows["origin"])}
        pandas = _pandas()
        frame = pandas.DataFrame(table_of(rows))
        if genotypes:
            frame = frame.join(pandas.DataFrame(rows["genotypes"], columns=[f"g{i}" for i in
                                                                            range(rows["genotypes"].shape[1])]))
        return frame

    def metrics(self, return_type: str = "dict"):
        """The metrics rows (metrics.jsonl, one per generation, `generation` from 0) as a dict of numpy arrays by
        column (NaN where a row lacks it), or with `return_type="pandas"` a DataFrame."""
        _check_return_type(return_type)
        import numpy as np

        rows = self.folder.rows()
        if return_type == "pandas":
            return _pandas().DataFrame(rows)
        columns = list(dict.fromkeys(key for row in rows for key in row))
        return {key: np.array([np.nan if row.get(key) is None else row[key] for row in rows]) for key in columns}


def _check_return_type(return_type: str) -> None:
    if return_type not in RETURN_TYPES:
        raise ValueError(f"return_type must be one of {list(RETURN_TYPES)}, got {return_type!r}")


def _pandas():
    try:
        import pandas
    except ImportError:
        raise ImportError('return_type="pandas" needs pandas: pip install "gacqd[pandas]" (or pandas)') from None
    return pandas

