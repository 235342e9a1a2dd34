"""`gacqd run` / `gacqd resume`: check, start or join the services, run the config's loop, show progress, plot.

With no addresses everything is local: an embedded Ray (loopback only) and an archive server on
127.0.0.1 serving the run directory's own durable archive. `--address` joins a Ray cluster and
`--archive host:port` uses a remote archive service instead. Light to import: JAX, MJX and Ray load only
once the checks before a run have passed (`Session`).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import os
import signal
import threading
import time
from typing import TYPE_CHECKING

from services.common.config import RunConfig
from services.run import metrics as M
from services.run import pipelines, preflight, tensorboard
from services.run.pipelines import loop_class, pipeline_of
from services.run.progress import Progress, generation_cost
from services.run.run_dir import RunDirectory

if TYPE_CHECKING:
    from services.run.pipelines import Loop

log = logging.getLogger("gacqd.run")


class Session:
    """One run or resume of `config` in `run_dir`: checked when made (`services.run.preflight`: a one-line
    `CommandError` before anything starts), then `execute()`d to its budget."""

    def __init__(self, config: RunConfig, run_dir: str, resume: bool = False, address: str | None = None,
                 archive: str | None = None, token: str | None = None, quiet: bool = False,
                 tls: bool | str | None = None):
        self.config, self.resume, self.quiet = pipelines.resolve(config, address), resume, quiet
        self.address, self.archive, self.token, self.tls = address, archive, token, tls
        self.run = RunDirectory(run_dir)
        preflight.check(self.config, self.run, resume, address, archive, token, tls)

    def execute(self) -> dict:
        """Run (or resume) to the budget; returns a summary with the paths of the results. A new run that
        fails to start (its services, its compilation) leaves no run directory behind."""
        from services.run.processes import Services

        config, run, resume, archive = self.config, self.run, self.resume, self.archive
        pipeline = pipeline_of(config)
        info = run.open()[1] if resume else run.create(config)
        run.record_archive(archive)
        started = False
        try:
            services = Services(config, run, pipeline, self.address, archive, self.token, self.tls)
            scalars = None
            try:
                import jax

                from services.run.state import RunState

                if not pipeline.in_process:
                    # The driver's own JAX work (keys, random genotypes) is tiny: keep it off the GPUs the actors
                    # share (JAX, imported while Ray started, has not chosen a device yet).
                    jax.config.update("jax_platforms", "cpu")
                loop_cls = loop_class(config)
                progress = Progress(config, self.quiet)
                state = RunState(config, run, info, services.archive, services.learner)
                state.archive_shared = bool(archive)
                if resume:
                    start = state.restore()
                    log.info("resuming %s at generation %d (%d evaluations)", run.path, start, state.evaluations)
                scalars = tensorboard.run_writer(run, resume)

                def on_generation(row: dict) -> None:
                    progress(row)
                    scalars(row)

                state.on_generation = on_generation
                loop = loop_cls(state, services.pool, services.learner)
                with _sigterm_as_interrupt():
                    compile_seconds = compile_ahead(loop, config, services.learner is not None and not pipeline.trainer,
                                                    with_actors=not pipeline.in_process)
                    services.log_placement()
                    started = True
                    try:
                        evaluations_before = state.evaluations
                        reason = loop.run()
                        run.add_transfers(state.evaluations - evaluations_before, services.transfers())
                    except KeyboardInterrupt:
                        state.checkpoint()
                        progress.close()
                        print(f"interrupted: checkpoint of generation {state.generation:,} written "
                              f"({state.evaluations:,} evaluations); continue with `gacqd resume {run.path}`")
                        raise
                progress.close()
                devices = services.devices()
                with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="gacqd-plots") as drawing:
                    plots = drawing.submit(write_plots, run, config, services.archive)
                    services.stop_actors()  # meanwhile
                    plots = plots.result()
            finally:
                if scalars is not None:
                    scalars.close()
                services.close()
        except BaseException:
            if not started and not resume:
                run.remove_created()
            raise
        last = run.rows()[-1]
        return {"run_dir": run.path, "stopped_by": reason, "generations": state.generation,
                "evaluations": state.evaluations, **{k: last[k] for k in M.CURVES}, "metrics": run.metrics_csv,
                "plots": plots, "pipeline": config.pipeline, "devices": devices, "compile_seconds": compile_seconds}


def execute(config: RunConfig, run_dir: str, resume: bool = False, address: str | None = None,
            archive: str | None = None, token: str | None = None, quiet: bool = False,
            tls: bool | str | None = None) -> dict:
    """Check, then run (or resume) `config` in `run_dir` to its budget: `Session(...).execute()`."""
    return Session(config, run_dir, resume, address, archive, token, quiet, tls).execute()


def compile_ahead(loop: Loop, config: RunConfig, with_learner: bool, with_actors: bool) -> float:
    """Compile a generation's programs before the first one, saying what compiles and where it is cached,
    and what a generation will cost; returns the seconds it took. `with_actors`: the time includes the Ray
    actors' start (the driver compiles its own programs meanwhile)."""
    what = loop.describe(config) + (" and the learner's train() and vary()" if with_learner else "")
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    log.info("compiling %s%s", what, f"; cached in {cache}, so later runs of these shapes load them in seconds"
             if cache else " (no persistent compilation cache)")
    start = time.perf_counter()
    parts = loop.compile()
    seconds = time.perf_counter() - start
    log.info("compiled in %.1f s%s (%s)", seconds, ", the actors' start included" * with_actors,
             ", ".join(f"{name} {seconds:.1f} s" for name, seconds in parts.items()))
    log.info("each generation: %s", generation_cost(config, loop.state.generation))
    return seconds


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (`ray job stop`, `timeout`, Slurm, a container stop) stops the run like Ctrl-C: checkpoint
    first. The embedded Ray's processes run in a session of their own (`learner.runtime.cluster`), so a SIGTERM
    to the run's process group leaves them up for that checkpoint."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def write_plots(run: RunDirectory, config: RunConfig, archive) -> list[str]:
    """Progress curves (QD-score, coverage, max fitness vs evaluations and wall-clock) and the archive
    (every elite); none, with a warning, where matplotlib is missing (`gacqd compare RUN_DIR` draws them later)."""
    try:
        from services.archive.plot import plot_served_archive
        from services.run.compare import group_runs, load_run, plot_curves
    except ImportError as err:
        log.warning("plots skipped: %s", err)
        return []

    os.makedirs(run.plots, exist_ok=True)
    paths = plot_curves(group_runs([load_run(run.path)]), run.plots, M.CURVES)
    path, _ = plot_served_archive(archive, os.path.join(run.plots, "archive.png"),
                                  f"{config.preset} on {config.task.name}")
    return paths + [path]
