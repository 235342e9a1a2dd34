"""`gacqd run` / `gacqd resume`: start or join the services, run the config's loop, show progress, plot.

With no addresses everything is local: an embedded Ray (loopback only) and an archive server on
127.0.0.1 serving the run directory's own durable archive. `--address` joins a Ray cluster and
`--archive host:port` uses a remote archive service instead.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import signal
import statistics
import sys
import threading
import time
from typing import TextIO

from services.run import metrics as M
from services.run import tensorboard
from services.run.config import RunConfig
from services.run.pipelines import Loop, loop_class
from services.run.run_dir import RunDirectory
from services.run.state import RunState, budget_reached, eta_seconds, generations_planned, start_key

log = logging.getLogger("gacqd.run")
ARCHIVE_RECONNECT_S = 120.0  # how long a run waits for a remote archive service that stopped answering


def default_run_dir(config: RunConfig) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return os.path.join("runs", f"{config.preset}_{config.task.name}_s{config.seed}_{stamp}")


class Progress:
    """One line per generation: rewritten in place on a terminal, appended otherwise (or with quiet).

    The ETA is at the median pace of the last 10 generations, leaving out the first of this session
    (which pays for what was not compiled ahead); until a second one ends there is none.
    """

    def __init__(self, config: RunConfig, quiet: bool = False, stream: TextIO = sys.stdout):
        self.config, self.stream = config, stream
        self.live = stream.isatty() and not quiet
        self.recent: collections.deque[float] = collections.deque(maxlen=10)
        self.seen = 0
        planned = generations_planned(config)
        self.of = f"/{planned:,}" if planned else ""

    def __call__(self, row: dict) -> None:
        self.seen += 1
        if self.seen > 1:
            self.recent.append(row[M.TIME_GENERATION])
        eta = eta_seconds(self.config, row, statistics.median(self.recent)) if self.recent else None
        best, rate = row[M.MAX_FITNESS], row.get(M.ENV_STEPS_PER_S)
        done = f"{row[M.GENERATION] + 1:,}{self.of}"
        text = (f"gen {done:>11}  evals {row[M.EVALUATIONS]:>9,}  QD {row[M.QD_SCORE]:>12,.1f}  "
                f"cov {row[M.COVERAGE]:5.1f}%  max {'-' if best is None else f'{best:9.2f}'}  "
                f"{row[M.TIME_GENERATION]:6.2f} s/gen  {rate or 0:>9,.0f} env steps/s  ETA {format_seconds(eta)}")
        if self.live:
            self.stream.write("\r\033[K" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.live:
            self.stream.write("\n")
            self.stream.flush()


def format_seconds(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s" if m else f"{s}s"


def generation_cost(config: RunConfig) -> str:
    """What one generation computes, in words: evaluations and env steps, and the learner's steps."""
    c, t, B = config.learner, config.task, config.batch_size
    words = f"{B} evaluations of up to {t.episode_length:,} steps"
    if config.mode == "single-policy":
        updates = B * t.episode_length * config.single_policy.critic_updates_per_transition
        return (f"{B} environments x {t.episode_length:,} steps of training with {updates:,.0f} critic updates, then "
                "the greedy actor's evaluation")
    if config.needs_learner:
        from services.run.offspring import batch_split

        pg = batch_split(config).pg
        words += (f"; the learner's train() of G = {c.num_loops:,} loops: {c.num_loops * c.critic_steps:,} critic and "
                  f"{c.num_loops * c.actor_steps:,} actor steps of {c.batch_size} transitions, and PG variation: "
                  f"{pg} offspring x {c.pg_steps} steps")
    return words


class Services:
    """The processes one run uses, started (or joined) together and stopped together: the archive service
    (embedded or remote) and, for the loops that use them, Ray's evaluator pool and learner."""

    def __init__(self, config: RunConfig, run: RunDirectory, loop: type[Loop], address: str | None = None,
                 archive: str | None = None, token: str | None = None, tls: bool | str | None = None):
        from learner import transfers

        self.server = self.archive = self.pool = self.learner = self.address_file = None
        self.started_ray = False
        self.driver_counts = transfers.counts()  # this process's counts go on over runs: the run's are the rest
        try:
            if not loop.in_process:  # Ray's processes start before this one serves gRPC (they fork)
                self._start_ray(address)
            self._open_archive(config, run, archive, token, tls)
            if not loop.in_process:
                self._start_actors(config, loop)
        except BaseException:
            self.close()
            raise

    def _open_archive(self, config: RunConfig, run: RunDirectory, archive: str | None, token: str | None,
                      tls: bool | str | None) -> None:
        from services.archive.client import ArchiveClient

        if archive:
            self.archive = ArchiveClient(archive, token=token, tls=tls)
        else:
            self.server = self._embedded_archive(config, run)
            self.archive = ArchiveClient(self.server.address)
            self.address_file = run.archive_address  # for `gacqd view RUN_DIR` while the run runs
            with open(self.address_file, "w") as f:
                f.write(self.server.address)
        problem = archive_mismatch(self.archive.info(), config)
        if problem:
            raise ValueError(f"the archive at {self.archive.address} {problem}")
        if archive:  # once it answered: a restarted service is waited for, its requests retried under their ids
            self.archive.reconnect_s = ARCHIVE_RECONNECT_S

    def _start_ray(self, address: str | None) -> None:
        import ray

        from services.run.runtime import connect_ray, start_local_ray

        self.started_ray = not ray.is_initialized()
        if address:
            connect_ray(address, log_to_driver=False)
        else:
            start_local_ray(log_to_driver=False)

    def _start_actors(self, config: RunConfig, loop: type[Loop]) -> None:
        """The learner (or trainer) and the evaluator pool the loop asks for, on the Ray cluster."""
        import ray

        from evaluators.rollout import EvaluatorConfig, build_evaluator

        cluster_gpus = ray.cluster_resources().get("GPU", 0.0)
        e = config.evaluation
        learner_gpus, worker_gpus = placement(cluster_gpus, e.num_workers)
        if e.gpus_per_worker >= 0:
            worker_gpus = e.gpus_per_worker
        evaluator = EvaluatorConfig(config.task.name, config.task.episode_length, config.policy_spec,
                                    stochastic=config.stochastic_evaluation, start_key=start_key(config))
        local = build_evaluator(evaluator)  # one model load in the driver, shared with the pool
        # The learner first: placed by Ray's default (the driver's node where it fits, a GPU node when it
        # asks for a GPU), so the evaluators spread over the nodes left
        if loop.trainer:
            self.learner = self._single_policy_trainer(config, learner_gpus)
        elif config.needs_learner:
            from learner.service import start_learner

            self.learner = start_learner(config.learner, local.policy.obs_size, local.policy.action_size,
                                         config.seed, learner_gpus)
        if loop.streaming:
            from evaluators.stream_pool import StreamingPool

            self.pool = StreamingPool(evaluator, e.num_workers, e.slots, e.chunk_steps, worker_gpus,
                                      placement=e.placement, local=local)
        else:
            from evaluators.pool import EvaluatorPool

            self.pool = EvaluatorPool(evaluator, e.num_workers, worker_gpus, placement=e.placement, local=local)
        log.info("placement: learner %.2f GPU, %d evaluator workers x %.2f GPU (cluster: %.1f GPUs, %d nodes)",
                 learner_gpus, e.num_workers, worker_gpus, cluster_gpus, sum(node["Alive"] for node in ray.nodes()))
        for w, (pid, node) in enumerate(self.pool.placement()):
            log.info("evaluator worker %d: pid %d on node %s", w, pid, node)
        if self.learner is not None:
            pid, node = ray.get(self.learner.where.remote())
            log.info("learner: pid %d on node %s", pid, node)

    @staticmethod
    def _embedded_archive(config: RunConfig, run: RunDirectory):
        from services.archive.server import ArchiveServer

        return ArchiveServer(open_archive_store(config, run.archive), host="127.0.0.1", port=0)

    @staticmethod
    def _single_policy_trainer(config: RunConfig, num_gpus: float):
        import ray

        from services.run.single_policy_service import SinglePolicyService

        env_vars = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
        if num_gpus == 0:
            env_vars["JAX_PLATFORMS"] = "cpu"
        actor = ray.remote(SinglePolicyService).options(num_cpus=1, num_gpus=num_gpus,
                                                        runtime_env={"env_vars": env_vars})
        return actor.remote(config)

    def transfers(self) -> list[dict]:
        """The bytes each process of the run moved since these services started (`learner.transfers`): this one,
        the evaluators', the learner's."""
        from learner import transfers

        now = transfers.counts()
        processes = [{"process": "driver", **{k: v - self.driver_counts[k] for k, v in now.items()}}]
        if self.pool is not None:
            processes += [{"process": f"evaluator {i}", **c} for i, c in enumerate(self.pool.transfers())]
        if self.learner is not None and hasattr(self.learner, "transfers"):
            import ray

            processes.append({"process": "learner", **ray.get(self.learner.transfers.remote())})
        return processes

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown()
        if self.learner is not None:
            import ray

            ray.kill(self.learner)
        if self.archive is not None:
            self.archive.close()
        if self.address_file is not None and os.path.exists(self.address_file):
            os.remove(self.address_file)
        if self.server is not None:
            self.server.stop()
        if self.started_ray:
            import ray

            ray.shutdown()


def placement(cluster_gpus: float, num_workers: int) -> tuple[float, float]:
    """(learner GPUs, GPUs per evaluator worker): share one GPU half and half; with several GPUs the
    learner takes GPU 0 and the workers share the others (whole GPUs each where there are enough)."""
    if cluster_gpus <= 0:
        return 0.0, 0.0
    if cluster_gpus < 2:
        return cluster_gpus / 2, cluster_gpus / 2 / num_workers
    per_worker = (cluster_gpus - 1) / num_workers
    return 1.0, float(math.floor(per_worker)) if per_worker >= 1 else per_worker


def open_archive_store(config: RunConfig, directory: str, check: bool = True):
    """The durable archive for `config` in `directory`: recovered if it holds one (which must suit the
    config, unless not `check`), else created with the config's tessellation, task, episode length, policy
    definition, action sampling and start key."""
    from archive_store.store import ArchiveStore
    from archive_store.tessellation import parse_tessellation
    from evaluators.task_specs import TASKS
    from services.archive.server import create_store

    if ArchiveStore.exists(directory):
        store = ArchiveStore(directory)
        problem = archive_mismatch(store.info, config) if check else None
        if problem:
            store.close()
            raise ValueError(f"the archive in {directory} {problem}")
        return store
    a = config.archive
    dims = len(TASKS[config.task.name].feet)  # the descriptor's size, without loading the model
    tessellation = parse_tessellation(a.grid or None, None if a.grid else a.cvt_cells, dims, seed=a.cvt_seed)
    return create_store(directory, config.task.name, tessellation, config.task.episode_length,
                        config.policy_spec.to_dict(), config.stochastic_evaluation, start_key(config))


def archive_mismatch(info: dict, config: RunConfig) -> str | None:
    """What makes an archive (its info) unfit for a run of `config`, or None. Archives made before their
    info recorded `stochastic` are taken as they are on that point; those made before it recorded
    `start_key` hold evaluations from random starts."""
    key = start_key(config)
    expected = {"task": config.task.name, "episode_length": config.task.episode_length,
                "policy": config.policy_spec.to_dict(), "stochastic": config.stochastic_evaluation,
                "start_key": None if key is None else list(key)}
    for name, value in expected.items():
        if info.get(name, value if name == "stochastic" else None) != value:
            return f"holds {name}={info.get(name)!r}, this run needs {value!r}"
    return None


def resume_problem(run: RunDirectory, config: RunConfig) -> str | None:
    """Why resuming `run` with `config` would do nothing (its budget is used up), or None; read from its
    files alone, before any service starts."""
    rows = run.rows()
    if not rows:
        return None
    last = rows[-1]
    reason = budget_reached(config, last[M.GENERATION] + 1, last[M.EVALUATIONS], last[M.TIME])
    if reason is None:
        return None
    return (f"{run.path} has finished: {reason} is reached ({last[M.GENERATION] + 1:,} generations, "
            f"{last[M.EVALUATIONS]:,} evaluations). Give a larger budget to go on: gacqd resume {run.path} "
            "--generations N (or --evaluations N, --time-limit T)")


def execute(config: RunConfig, run_dir: str, resume: bool = False, address: str | None = None,
            archive: str | None = None, token: str | None = None, quiet: bool = False,
            tls: bool | str | None = None) -> dict:
    """Run (or resume) to the budget; returns a summary with the paths of the results. A new run that fails
    to start (its services, its compilation) leaves no run directory behind."""
    import jax

    loop_cls = loop_class(config)
    if loop_cls.in_process and address:
        raise ValueError(f"pipeline {config.pipeline!r} runs in this process on its one device and uses no Ray "
                         "cluster: leave out --address, or choose pipeline=sync or async to spread a run over one")
    if not loop_cls.in_process:
        # The driver's own JAX work (keys, random genotypes) is tiny: keep it off the GPUs the actors share.
        jax.config.update("jax_platforms", "cpu")
    run = RunDirectory(run_dir)
    info = run.open()[1] if resume else run.create(config)
    started = False
    try:
        services = Services(config, run, loop_cls, address, archive, token, tls)
        scalars = None
        try:
            progress = Progress(config, quiet)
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
                compile_ahead(loop, config, services.learner is not None)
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
            try:
                plots = write_plots(run, config, services.archive)
            except ImportError as err:  # a partial install; `gacqd compare RUN_DIR` can draw them later
                log.warning("plots skipped: %s", err)
                plots = []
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
            "plots": plots}


def compile_ahead(loop: Loop, config: RunConfig, with_learner: bool) -> None:
    """Compile a generation's programs before the first one, saying what compiles and where it is cached,
    and what a generation will cost."""
    what = loop.describe(config) + (" and the learner's train() and vary()" if with_learner and not loop.trainer
                                    else "")
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    log.info("compiling %s%s", what, f"; cached in {cache}, so later runs of these shapes load them in seconds"
             if cache else " (no persistent compilation cache)")
    start = time.perf_counter()
    parts = loop.compile()
    log.info("compiled in %.1f s (%s)", time.perf_counter() - start,
             ", ".join(f"{name} {seconds:.1f} s" for name, seconds in parts.items()))
    log.info("each generation: %s", generation_cost(config))


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (`ray job stop`, `timeout`, Slurm, a container stop) stops the run like Ctrl-C: checkpoint
    first. The embedded Ray's processes run in a session of their own (`services.run.runtime`), so a SIGTERM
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
    (every elite)."""
    from services.archive.plot import plot_served_archive
    from services.run.compare import group_runs, load_run, plot_curves

    os.makedirs(run.plots, exist_ok=True)
    paths = plot_curves(group_runs([load_run(run.path)]), run.plots, M.CURVES)
    path, _ = plot_served_archive(archive, os.path.join(run.plots, "archive.png"),
                                  f"{config.preset} on {config.task.name}")
    return paths + [path]
