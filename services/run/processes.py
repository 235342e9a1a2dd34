"""The processes one run uses, started (or joined) together and stopped together: the archive service
(embedded or remote) and, for the loops that use them, Ray's evaluator pool and learner; and how a run
places them on the cluster's GPUs."""

from __future__ import annotations

import contextlib
import importlib
import logging
import math
import threading

from services.archive import stores
from services.common.config import RunConfig
from services.run.pipelines import Pipeline
from services.run.run_dir import RunDirectory

log = logging.getLogger("gacqd.run")
# what the driver of a Ray run imports (JAX, Flax, the loops: seconds; MJX loads in the evaluators only), imported
# while Ray and the actors start
_DRIVER_MODULES = ("jax", "evaluators.pool", "learner.service", "services.run.state")
ARCHIVE_RECONNECT_S = 120.0  # how long a run waits for a remote archive service that stopped answering


class Services:
    """The processes one run uses, started (or joined) together and stopped together: the archive service
    (embedded or remote) and, for the loops that use them, Ray's evaluator pool and learner."""

    def __init__(self, config: RunConfig, run: RunDirectory, pipeline: Pipeline, address: str | None = None,
                 archive: str | None = None, token: str | None = None, tls: bool | str | None = None):
        self.server = self.archive = self.pool = self.learner = self.run_with_address = None
        self.started_ray = False
        try:
            if pipeline.in_process:
                self._open_archive(config, run, archive, token, tls)
            else:
                # The driver's modules import on a thread meanwhile. Ray's processes start before this one serves
                # gRPC (they fork); the actors' processes start while the archive opens.
                with _importing(_DRIVER_MODULES + (pipeline.loop.partition(":")[0],)):
                    self._start_ray(address)
                    self._start_actors(config, pipeline)
                    self._open_archive(config, run, archive, token, tls)
                log.info(self._placement)
            from learner.runtime import transfers  # JAX: imported by now

            self.driver_counts = transfers.counts()  # this process's counts go on over runs: the run's are the rest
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
            run.write_archive_address(self.server.address)  # for `gacqd view RUN_DIR` while the run runs
            self.run_with_address = run
        problem = stores.mismatch(self.archive.info(), config)
        if problem:
            raise ValueError(f"the archive at {self.archive.address} {problem}")
        if archive:  # once it answered: a restarted service is waited for, its requests retried under their ids
            self.archive.reconnect_s = ARCHIVE_RECONNECT_S

    def _start_ray(self, address: str | None) -> None:
        import ray

        from learner.runtime.cluster import connect_ray, start_local_ray

        self.started_ray = not ray.is_initialized()
        if address:
            connect_ray(address, log_to_driver=False)
        else:
            start_local_ray(log_to_driver=False)

    def _start_actors(self, config: RunConfig, pipeline: Pipeline) -> None:
        """The learner (or trainer) and the evaluator pool the pipeline asks for, on the Ray cluster (asked
        for: their processes start meanwhile)."""
        import ray

        from evaluators.evaluation import EvaluatorConfig
        from evaluators.task_specs import TASKS

        cluster_gpus = ray.cluster_resources().get("GPU", 0.0)
        e = config.evaluation
        learner_gpus, worker_gpus = placement(cluster_gpus, e.num_workers)
        if e.gpus_per_worker >= 0:
            worker_gpus = e.gpus_per_worker
        evaluator = EvaluatorConfig(config.task.name, config.task.episode_length, config.policy_spec,
                                    stochastic=config.stochastic_evaluation, start_key=config.start_key)
        # The learner first: placed by Ray's default (the driver's node where it fits, a GPU node when it
        # asks for a GPU), so the evaluators spread over the nodes left. Each starts in its own process at once.
        if pipeline.trainer:
            self.learner = self._single_policy_trainer(config, learner_gpus)
        elif config.needs_learner:
            from learner.service import start_learner

            task = TASKS[config.task.name]
            self.learner = start_learner(config.learner.for_batch(config.batch_size), task.obs_size, task.action_size,
                                         config.seed, learner_gpus)
        from evaluators.pool import EvaluatorPool

        self.pool = EvaluatorPool(evaluator, e.num_workers, worker_gpus, placement=e.placement)
        self._placement = (f"placement: learner {learner_gpus:.2f} GPU, {e.num_workers} evaluator workers x "
                           f"{worker_gpus:.2f} GPU (cluster: {cluster_gpus:.1f} GPUs, "
                           f"{sum(node['Alive'] for node in ray.nodes())} nodes)")

    def log_placement(self) -> None:
        """Where the actors run (asked once they have started: each answers when its process is up)."""
        import ray

        if self.pool is None:
            return
        for w, (pid, node) in enumerate(self.pool.placement()):
            log.info("evaluator worker %d: pid %d on node %s", w, pid, node)
        if self.learner is not None:
            pid, node = ray.get(self.learner.where.remote())
            log.info("learner: pid %d on node %s", pid, node)

    @staticmethod
    def _embedded_archive(config: RunConfig, run: RunDirectory):
        from services.archive.server import ArchiveServer

        store = stores.open_store(config, run.archive)
        store.archive.tessellation.prepare()  # while the actors start, not in the first insert
        return ArchiveServer(store, host="127.0.0.1", port=0)

    @staticmethod
    def _single_policy_trainer(config: RunConfig, num_gpus: float):
        import ray

        from learner.runtime import actors
        from services.run.single_policy_service import SinglePolicyService

        actor = ray.remote(SinglePolicyService).options(**actors.actor_options(num_gpus, num_cpus=1))
        return actor.remote(config)

    def transfers(self) -> list[dict]:
        """The bytes each process of the run moved since these services started (`learner.runtime.transfers`): this one,
        the evaluators', the learner's."""
        from learner.runtime import transfers

        now = transfers.counts()
        processes = [{"process": "driver", **{k: v - self.driver_counts[k] for k, v in now.items()}}]
        if self.pool is not None:
            processes += [{"process": f"evaluator {i}", **c} for i, c in enumerate(self.pool.transfers())]
        if self.learner is not None and hasattr(self.learner, "transfers"):
            import ray

            processes.append({"process": "learner", **ray.get(self.learner.transfers.remote())})
        return processes

    def devices(self) -> dict[str, list[str]]:
        """The JAX device each process of the run computed on (`learner.runtime.transfers.device_name`), by role."""
        from learner.runtime import transfers

        devices = {"driver": [transfers.device_name()]}
        if self.pool is not None:
            devices["evaluators"] = self.pool.worker_devices()
        if self.learner is not None and hasattr(self.learner, "device"):
            import ray

            devices["learner"] = [ray.get(self.learner.device.remote())]
        return devices

    def stop_actors(self) -> None:
        """Stop the evaluator pool, the learner and the Ray this run started (the archive stays open)."""
        if self.pool is not None:
            self.pool.shutdown()
            self.pool = None
        if self.learner is not None:
            import ray

            ray.kill(self.learner)
            self.learner = None
        if self.started_ray:
            import ray

            ray.shutdown()
            self.started_ray = False

    def close(self) -> None:
        """Stop everything: the actors, then the archive (and its embedded server)."""
        self.stop_actors()
        if self.archive is not None:
            self.archive.close()
        if self.run_with_address is not None:
            self.run_with_address.remove_archive_address()
        if self.server is not None:
            self.server.stop()


def placement(cluster_gpus: float, num_workers: int) -> tuple[float, float]:
    """(learner GPUs, GPUs per evaluator worker): share one GPU half and half; with several GPUs the
    learner takes GPU 0 and the workers share the others (whole GPUs each where there are enough)."""
    if cluster_gpus <= 0:
        return 0.0, 0.0
    if cluster_gpus < 2:
        return cluster_gpus / 2, cluster_gpus / 2 / num_workers
    per_worker = (cluster_gpus - 1) / num_workers
    return 1.0, float(math.floor(per_worker)) if per_worker >= 1 else per_worker


@contextlib.contextmanager
def _importing(modules: tuple[str, ...]):
    """Import `modules` on a thread while the block runs (Ray's start waits seconds on its processes), and
    wait for them at its end. A module that fails to import here fails again, with its error, where it is
    used."""

    def load() -> None:
        for name in modules:
            try:
                importlib.import_module(name)
            except ImportError:
                return

    thread = threading.Thread(target=load, name="gacqd-imports", daemon=True)
    thread.start()
    try:
        yield
    finally:
        thread.join()
