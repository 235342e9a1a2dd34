"""The evaluator pool: W Ray actors, each with a compiled rollout, sharing out a batch of policies.

Results come back in order; transitions stay in Ray's object store and are handed on as object
references (the learner fetches them, the caller never has to). A worker that dies mid-batch is
restarted by Ray and its share re-run on the new process, so a batch is never lost or half-counted.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from typing import Any

import jax
import numpy as np
import ray

from evaluators.evaluation import Evaluation, EvaluatorConfig, Transitions, policy_keys
from learner.runtime import actors, faults, transfers

log = logging.getLogger("gacqd.evaluators")
PLACEMENTS = ("spread", "pack")
RESTART_WAIT_S = 300  # how long a lost worker's share waits for Ray to restart it


def scheduling_strategy(placement: str) -> str:
    """Ray's scheduling strategy for evaluator workers: "spread" over the nodes (one per node while there are
    nodes enough), or "pack" them (Ray's default: fill a node before the next)."""
    if placement not in PLACEMENTS:
        raise ValueError(f"placement must be one of {list(PLACEMENTS)}, got {placement!r}")
    return "SPREAD" if placement == "spread" else "DEFAULT"


class EvaluatorWorker:
    """One evaluator process: builds the rollout once and compiles it once per batch shape."""

    def __init__(self, config: EvaluatorConfig):
        from evaluators.rollout import build_evaluator  # MJX: loaded in the worker's process, never the driver's

        self.config = config
        self.evaluator = build_evaluator(config)
        self.calls = 0  # evaluate() calls in this process (`learner.runtime.faults`)

    @ray.method(num_returns=3)
    def evaluate(self, genotypes: np.ndarray, keys: np.ndarray) -> tuple[Evaluation, Transitions, tuple[int, str]]:
        """Roll out `genotypes` with per-policy `keys`; both results are host arrays, then (pid, node id)."""
        self.calls += 1
        faults.point("rollout", self.calls)
        transfers.count(transfers.FROM_PROCESS, (genotypes, keys))
        return *transfers.to_host(self.evaluator(genotypes, keys)), self.where()

    def transfers(self) -> dict[str, int]:
        """This process's bytes moved (`learner.runtime.transfers`)."""
        return transfers.counts()

    def where(self) -> tuple[int, str]:
        """(process id, Ray node id) of this worker."""
        return os.getpid(), ray.get_runtime_context().get_node_id()

    def warmup(self, batch_size: int) -> float:
        """Compile (or load from the cache) the rollout for `batch_size`; returns the seconds it took."""
        start = time.perf_counter()
        genotypes = np.zeros((batch_size, self.evaluator.genotype_size), np.float32)
        jax.block_until_ready(self.evaluator(genotypes, policy_keys(jax.random.PRNGKey(0), batch_size)))
        return time.perf_counter() - start

    def pid(self) -> int:
        return os.getpid()

    def device(self) -> str:
        """The JAX device this worker computes on (`transfers.device_name`)."""
        return transfers.device_name()

    def gpu_ids(self) -> list[int]:
        """The GPUs Ray gave this worker (its CUDA_VISIBLE_DEVICES)."""
        return [int(i) for i in ray.get_gpu_ids()]


class EvaluatorPoolError(RuntimeError):
    """A share of a batch could not be evaluated even after the worker's restarts."""


@dataclasses.dataclass
class PoolResult:
    """A batch's evaluation, in the order of its genotypes, and its transitions in the object store.

    `keys` and `slots` say how each policy was evaluated: its per-policy key, and its slot in its worker's
    batch with that batch's size. Under the same key, in the same slot of a batch of the same size, on the
    same kind of device, an evaluation is bit for bit the same (`services.run.playback` plays an elite back so).
    """

    evaluation: Evaluation
    transitions: list[ray.ObjectRef]  # one `Transitions` per worker share, in batch order
    shares: list[int]  # the number of policies in each share
    keys: np.ndarray  # [B, 2] uint32
    slots: np.ndarray  # [B, 2] int64: (slot in the share, share size)


class EvaluatorPool:
    """W evaluator workers on the current Ray cluster (call `ray.init` or `start_local_ray` first).

    `gpus_per_worker=None` shares the cluster's GPUs out evenly (fractions when W exceeds them) and
    runs on the CPU when there are none.
    """

    def __init__(self, config: EvaluatorConfig, num_workers: int = 1, gpus_per_worker: float | None = None,
                 cpus_per_worker: float = 1.0, max_restarts: int = 3, placement: str = "spread"):
        if num_workers < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
        if not ray.is_initialized():
            raise RuntimeError("EvaluatorPool needs a running Ray: call learner.runtime.cluster.start_local_ray() "
                               "or ray.init(address=...) first")
        if gpus_per_worker is None:
            gpus_per_worker = actors.gpus_per_worker(num_workers)
        self.config = config
        self.num_workers = num_workers
        self.gpus_per_worker = gpus_per_worker
        self.max_restarts = max_restarts
        actor = ray.remote(EvaluatorWorker).options(**actors.actor_options(
            gpus_per_worker, num_cpus=cpus_per_worker, max_restarts=max_restarts, max_task_retries=max_restarts,
            scheduling_strategy=scheduling_strategy(placement)))
        self._workers = [actor.remote(config) for _ in range(num_workers)]
        self.policy = config.policy_network()
        self._where: list[tuple[int, str] | None] = [None] * num_workers  # (pid, node) last seen per worker

    @property
    def genotype_size(self) -> int:
        return self.config.genotype_size

    def split(self, batch_size: int) -> list[int]:
        """Share sizes: as even as possible, empty shares dropped."""
        return [len(s) for s in np.array_split(np.arange(batch_size), self.num_workers) if len(s)]

    def evaluate(self, genotypes: np.ndarray, key: jax.Array) -> PoolResult:
        """Evaluate a [B, genotype_size] float32 batch; the same `key` gives the same result."""
        self.config.check_genotypes(genotypes)
        keys = policy_keys(key, len(genotypes))
        shares = self.split(len(genotypes))
        bounds = np.cumsum([0] + shares)
        calls = [worker.evaluate.remote(genotypes[lo:hi], keys[lo:hi])
                 for worker, lo, hi in zip(self._workers, bounds[:-1], bounds[1:])]
        parts, where = [], []
        for w, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:])):
            deaths, start = 0, time.monotonic()
            while True:
                try:
                    parts.append(ray.get(calls[w][0]))
                    transfers.count(transfers.FROM_PROCESS, parts[-1])
                    where.append(ray.get(calls[w][2]))
                    break
                except ray.exceptions.RayActorError as err:  # lost, or unreachable until Ray sees its node gone
                    unreachable = isinstance(err, ray.exceptions.ActorUnavailableError)
                    deaths += not unreachable
                    if deaths > self.max_restarts or time.monotonic() - start > RESTART_WAIT_S:
                        raise EvaluatorPoolError(f"evaluator worker {w} was lost more often than its restarts "
                                                 f"allow, or not restarted within {RESTART_WAIT_S} s: {err}") from err
                    log.warning("evaluator worker %d is %s (%s); its share of the batch is sent again", w,
                                "unreachable" if unreachable else "lost", type(err).__name__)
                    time.sleep(1.0)
                    calls[w] = self._workers[w].evaluate.remote(genotypes[lo:hi], keys[lo:hi])
        self._note_restarts(where)
        transitions = [call[1] for call in calls]
        evaluation = Evaluation(*(np.concatenate(field) for field in zip(*parts)))
        slots = np.concatenate([np.stack([np.arange(n), np.full(n, n)], axis=1) for n in shares]).astype(np.int64)
        return PoolResult(evaluation, transitions, shares, keys, slots)

    def _note_restarts(self, where: list[tuple[int, str]]) -> None:
        for w, (seen, now) in enumerate(zip(self._where, where)):
            if seen is not None and seen != now:
                log.warning("evaluator worker %d was lost (pid %d on node %s) and restarted by Ray (pid %d on node "
                            "%s); its share of the batch was evaluated again there: the batch is complete, nothing "
                            "is counted twice", w, seen[0], seen[1][:12], now[0], now[1][:12])
            self._where[w] = now

    def placement(self) -> list[tuple[int, str]]:
        """(pid, Ray node id) of every worker now."""
        self._where = ray.get([w.where.remote() for w in self._workers])
        return list(self._where)

    def warmup(self, batch_size: int) -> list[float]:
        """Compile every worker's rollout for its share of `batch_size`; seconds per worker."""
        return ray.get([w.warmup.remote(n) for w, n in zip(self._workers, self.split(batch_size))])

    def worker_pids(self) -> list[int]:
        return ray.get([w.pid.remote() for w in self._workers])

    def transfers(self) -> list[dict[str, int]]:
        """Each worker's bytes moved (`learner.runtime.transfers`)."""
        return ray.get([w.transfers.remote() for w in self._workers])

    def worker_devices(self) -> list[str]:
        return ray.get([w.device.remote() for w in self._workers])

    def worker_gpu_ids(self) -> list[list[int]]:
        return ray.get([w.gpu_ids.remote() for w in self._workers])

    def shutdown(self) -> None:
        for worker in self._workers:
            ray.kill(worker)
        self._workers = []

    def __enter__(self) -> EvaluatorPool:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.shutdown()


def gather_transitions(result: PoolResult) -> Transitions:
    """Fetch a batch's transitions from the object store into one `Transitions` (batch order)."""
    parts: list[Transitions] = ray.get(result.transitions)
    return Transitions(*(None if field[0] is None else np.concatenate(field) for field in zip(*parts)))
