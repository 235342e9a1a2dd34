"""`gacqd run` / `gacqd resume`: start or join the services, run the coordinator, show progress, plot.

With no addresses everything is local: an embedded Ray (loopback only) and an archive server on
127.0.0.1 serving the run directory's own durable archive. `--address` joins a Ray cluster and
`--archive host:port` uses a remote archive service instead.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import signal
import statistics
import sys
import threading
import time
from typing import TextIO

from services.run.config import RunConfig
from services.run.coordinator import Coordinator, RunDirectory, eta_seconds, placement, start_key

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

    def __call__(self, row: dict) -> None:
        self.seen += 1
        if self.seen > 1:
            self.recent.append(row["time_generation"])
        eta = eta_seconds(self.config, row, statistics.median(self.recent)) if self.recent else None
        best = row["max_fitness"]
        text = (f"gen {row['generation']:>5}  evals {row['evaluations']:>9,}  QD {row['qd_score']:>12,.1f}  "
                f"cov {row['coverage']:5.1f}%  max {'-' if best is None else f'{best:9.2f}'}  "
                f"{row['time_generation']:6.2f} s/gen  {row['env_steps_per_s'] or 0:>9,.0f} env steps/s  "
                f"ETA {format_seconds(eta)}")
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


class Services:
    """The processes one run uses, started (or joined) together and stopped together."""

    def __init__(self, config: RunConfig, run: RunDirectory, address: str | None = None,
                 archive: str | None = None, token: str | None = None, tls: bool | str | None = None):
        import ray

        from evaluators.pool import EvaluatorPool
        from evaluators.rollout import EvaluatorConfig, build_evaluator
        from services.archive.client import ArchiveClient
        from services.run.runtime import connect_ray, start_local_ray

        self.started_ray = not ray.is_initialized()
        if address:
            connect_ray(address, log_to_driver=False)
        else:
            start_local_ray(log_to_driver=False)
        self.server = self.archive = None
        self.pool = self.learner = self.trainer = None
        try:
            if archive:
                self.archive = ArchiveClient(archive, token=token, tls=tls)
            else:
                self.server = self._embedded_archive(config, run)
                self.archive = ArchiveClient(self.server.address)
            self._check_archive(config)
            if archive:  # once it answered: a restarted service is waited for, its requests retried under their ids
                self.archive.reconnect_s = ARCHIVE_RECONNECT_S
            cluster_gpus = ray.cluster_resources().get("GPU", 0.0)
            e = config.evaluation
            learner_gpus, worker_gpus = placement(cluster_gpus, e.num_workers)
            if e.gpus_per_worker >= 0:
                worker_gpus = e.gpus_per_worker
            evaluator = EvaluatorConfig(config.task.name, config.task.episode_length, config.policy_spec,
                                        stochastic=config.stochastic_evaluation, start_key=start_key(config))
            local = build_evaluator(evaluator)  # one model load in the driver, shared with the pool
            policy = local.policy
            # The learner first: placed by Ray's default (the driver's node where it fits, a GPU node when it
            # asks for a GPU), so the evaluators spread over the nodes left
            if config.mode == "single-policy":
                self.trainer = self._single_policy_actor(config, learner_gpus)
            elif config.needs_learner:
                from learner.service import start_learner

                self.learner = start_learner(config.learner, policy.obs_size, policy.action_size, config.seed,
                                             learner_gpus)
            if config.pipeline == "async":
                from evaluators.stream_pool import StreamingPool

                self.pool = StreamingPool(evaluator, e.num_workers, e.slots, e.chunk_steps, worker_gpus,
                                          placement=e.placement, local=local)
            else:
                self.pool = EvaluatorPool(evaluator, e.num_workers, worker_gpus, placement=e.placement, local=local)
            log.info("placement: learner %.2f GPU, %d evaluator workers x %.2f GPU (cluster: %.1f GPUs, %d nodes)",
                     learner_gpus, e.num_workers, worker_gpus, cluster_gpus,
                     sum(node["Alive"] for node in ray.nodes()))
            for w, (pid, node) in enumerate(self.pool.placement()):
                log.info("evaluator worker %d: pid %d on node %s", w, pid, node)
            if self.learner is not None:
                pid, node = ray.get(self.learner.where.remote())
                log.info("learner: pid %d on node %s", pid, node)
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _embedded_archive(config: RunConfig, run: RunDirectory):
        from services.archive.server import ArchiveServer

        return ArchiveServer(open_archive_store(config, run.archive), host="127.0.0.1", port=0)

    def _check_archive(self, config: RunConfig) -> None:
        problem = archive_mismatch(self.archive.info(), config)
        if problem:
            raise ValueError(f"the archive at {self.archive.address} {problem}")

    @staticmethod
    def _single_policy_actor(config: RunConfig, num_gpus: float):
        import ray

        from services.run.single_policy_service import SinglePolicyService

        env_vars = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
        if num_gpus == 0:
            env_vars["JAX_PLATFORMS"] = "cpu"
        actor = ray.remote(SinglePolicyService).options(num_cpus=1, num_gpus=num_gpus,
                                                        runtime_env={"env_vars": env_vars})
        return actor.remote(config)

    def close(self) -> None:
        import ray

        if self.pool is not None:
            self.pool.shutdown()
        for actor in (self.learner, self.trainer):
            if actor is not None:
                ray.kill(actor)
        if self.archive is not None:
            self.archive.close()
        if self.server is not None:
            self.server.stop()
        if self.started_ray:
            ray.shutdown()


def open_archive_store(config: RunConfig, directory: str):
    """The durable archive for `config` in `directory`: recovered if it holds one (which must suit the
    config), else created with the config's tessellation, task, episode length and policy definition."""
    from archive_store.store import ArchiveStore
    from archive_store.tessellation import parse_tessellation
    from evaluators.tasks import make_task
    from services.archive.server import create_store

    if ArchiveStore.exists(directory):
        store = ArchiveStore(directory)
        problem = archive_mismatch(store.info, config)
        if problem:
            store.close()
            raise ValueError(f"the archive in {directory} {problem}")
        return store
    a = config.archive
    dims = make_task(config.task.name).descriptor_size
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


def execute(config: RunConfig, run_dir: str, resume: bool = False, address: str | None = None,
            archive: str | None = None, token: str | None = None, quiet: bool = False,
            tls: bool | str | None = None) -> dict:
    """Run (or resume) to the budget; returns a summary with the paths of the results."""
    import jax

    # The coordinator's own JAX work (keys, random genotypes) is tiny: keep it off the GPUs the actors share.
    jax.config.update("jax_platforms", "cpu")
    run = RunDirectory(run_dir)
    info = run.open()[1] if resume else run.create(config)
    services = Services(config, run, address, archive, token, tls)
    progress = Progress(config, quiet)
    try:
        coordinator = Coordinator(config, run, info, services.archive, services.pool, services.learner,
                                  services.trainer, on_generation=progress)
        if resume:
            start = coordinator.restore()
            log.info("resuming %s at generation %d (%d evaluations)", run.path, start, coordinator.evaluations)
        try:
            with _sigterm_as_interrupt():
                compile_ahead(coordinator, config)
                reason = coordinator.loop()
        except KeyboardInterrupt:
            coordinator.checkpoint()
            progress.close()
            print(f"interrupted: checkpoint written; continue with `gacqd resume {run.path}`")
            raise
        progress.close()
        try:
            plots = write_plots(run, config, services.archive)
        except ImportError as err:  # a partial install; `gacqd compare RUN_DIR` can draw them later
            log.warning("plots skipped: %s", err)
            plots = []
    finally:
        services.close()
    last = run.rows()[-1]
    return {"run_dir": run.path, "stopped_by": reason, "generations": coordinator.generation,
            "evaluations": coordinator.evaluations, "qd_score": last["qd_score"], "coverage": last["coverage"],
            "max_fitness": last["max_fitness"], "metrics": run.metrics_csv, "plots": plots}


def compile_ahead(coordinator: Coordinator, config: RunConfig) -> None:
    """Compile a generation's programs before the first one, saying what compiles and where it is cached."""
    t, b = config.task, config.batch_size
    if config.mode == "single-policy":
        what = (f"the trainer ({b} {t.name} environments x {t.episode_length} steps with their updates) and "
                f"the greedy actor's rollout")
    elif config.pipeline == "async":
        e = config.evaluation
        what = (f"the {t.name} streaming chunk ({e.slots} slots x {e.chunk_steps} steps, episodes of "
                f"{t.episode_length})")
        what += " and the learner's train() and vary()" if coordinator.learner is not None else ""
    else:
        what = f"the {t.name} rollout ({b} policies x {t.episode_length} steps)"
        what += " and the learner's train() and vary()" if coordinator.learner is not None else ""
    cache = os.environ.get("JAX_COMPILATION_CACHE_DIR")
    log.info("compiling %s%s", what, f"; cached in {cache}, so later runs of these shapes load them in seconds"
             if cache else " (no persistent compilation cache)")
    start = time.perf_counter()
    parts = coordinator.compile()
    log.info("compiled in %.1f s (%s)", time.perf_counter() - start,
             ", ".join(f"{name} {seconds:.1f} s" for name, seconds in parts.items()))


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM (`ray job stop`, a pod deleted) stops the run like Ctrl-C: checkpoint first."""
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
    paths = plot_curves(group_runs([load_run(run.path)]), run.plots, ("qd_score", "coverage", "max_fitness"))
    path, _ = plot_served_archive(archive, os.path.join(run.plots, "archive.png"),
                                  f"{config.preset} on {config.task.name}")
    return paths + [path]

