"""Evaluator throughput: env steps/s of the bare jitted rollout and of the Ray pool (transitions on the host).

    python -m benchmarks.evaluators --tasks ant_uni humanoid_uni --batch-sizes 128 1024 4096 \
        --episode-length 1000 --out benchmarks/results/evaluators.json

Bare: the jitted rollout on this process's default device, timed to `block_until_ready` (transitions
stay on the device). Pool: one `EvaluatorPool` worker per GPU (the whole card), timed from the call
until fitness and descriptors are back and the transitions are in Ray's object store on the host.
Each figure is the median of `--repeats` timed runs after a compile/warm-up run; XLA_FLAGS, the backend and the
device's peak memory in use after each size (per episode slot; the peak since the process started, so an
upper bound where a larger size ran before it) are recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import numpy as np

from benchmarks.common import card_name, versions, write_records


def median_seconds(fn, repeats: int) -> float:
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def bench_bare(config, batch_size: int, repeats: int) -> dict:
    from evaluators.rollout import build_evaluator, policy_keys

    evaluator = build_evaluator(config)
    genotypes = np.asarray(evaluator.policy.init_genotypes(jax.random.PRNGKey(0), batch_size))
    genotypes = jax.device_put(genotypes)
    start = time.perf_counter()
    jax.block_until_ready(evaluator(genotypes, policy_keys(jax.random.PRNGKey(1), batch_size)))
    compile_s = time.perf_counter() - start
    keys = [policy_keys(jax.random.PRNGKey(100 + i), batch_size) for i in range(repeats)]
    seconds = median_seconds(lambda i: jax.block_until_ready(evaluator(genotypes, keys[i])), repeats)
    stats = jax.devices()[0].memory_stats() or {}  # a GPU's (the CPU backend has none)
    peak = stats.get("peak_bytes_in_use")
    return {"bare_seconds": seconds, "bare_compile_seconds": compile_s, "bare_evaluations_per_s": batch_size / seconds,
            "peak_device_bytes": peak, "peak_device_bytes_per_slot": peak / batch_size if peak else None,
            "substep_unroll": evaluator.episode.substep_unroll,
            "solver": evaluator.task.solver_settings()}


def bench_pool(config, batch_size: int, repeats: int, workers: int) -> dict:
    import ray

    from evaluators.pool import EvaluatorPool, gather_transitions
    from evaluators.rollout import build_evaluator

    genotypes = np.asarray(build_evaluator(config).policy.init_genotypes(jax.random.PRNGKey(0), batch_size))
    with EvaluatorPool(config, num_workers=workers) as pool:
        warm_s = max(pool.warmup(batch_size))
        results = []

        def run(i):
            result = pool.evaluate(genotypes, jax.random.PRNGKey(100 + i))
            ray.wait(result.transitions, num_returns=len(result.transitions), fetch_local=False)
            results.append(result)

        seconds = median_seconds(run, repeats)
        start = time.perf_counter()
        transitions = gather_transitions(results[-1])
        fetch_s = time.perf_counter() - start
        return {"pool_seconds": seconds, "pool_warmup_seconds": warm_s, "pool_workers": workers,
                "pool_devices": pool.worker_devices(), "transitions_mib": sum(a.nbytes for a in transitions) / 2**20,
                "driver_fetch_seconds": fetch_s}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["ant_uni", "humanoid_uni"])
    parser.add_argument("--batch-sizes", nargs="+", type=int, default=[128, 1024, 4096])
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=0, help="pool workers (0: one per GPU, else 1)")
    parser.add_argument("--no-pool", action="store_true", help="time the bare rollout only")
    parser.add_argument("--substep-unroll", type=int, default=None,
                        help="physics steps per loop iteration (default: all on a GPU, 1 on a CPU)")
    parser.add_argument("--solver", default="newton", choices=["newton", "cg"])
    parser.add_argument("--label", default="", help="free text recorded with each record (e.g. the variant)")
    parser.add_argument("--out", default=None, help="JSON file: a list of records, one per (task, batch size)")
    parser.add_argument("--deadline", type=float, default=float("inf"), help="seconds after which no size starts")
    args = parser.parse_args()

    from evaluators.rollout import EvaluatorConfig
    from evaluators.task_specs import SolverSettings
    from learner.runtime.cluster import use_compilation_cache

    use_compilation_cache()
    if not args.no_pool:
        from learner.runtime.cluster import start_local_ray

        start_local_ray(log_to_driver=False)
    workers = args.workers or max(1, len([d for d in jax.devices() if d.platform == "gpu"]))
    card, vers = card_name(), versions()
    records, began = [], time.monotonic()
    for task in args.tasks:
        for batch_size in args.batch_sizes:
            if time.monotonic() - began > args.deadline:
                print(f"deadline: {task} B = {batch_size} left out", file=sys.stderr, flush=True)
                continue
            config = EvaluatorConfig(task, episode_length=args.episode_length, substep_unroll=args.substep_unroll,
                                     solver=SolverSettings(solver=args.solver))
            steps = batch_size * args.episode_length
            record = {"task": task, "batch_size": batch_size, "episode_length": args.episode_length,
                      "card": card, "backend": jax.default_backend(), "versions": vers,
                      "xla_flags": os.environ.get("XLA_FLAGS", ""),
                      "label": args.label, "repeats": args.repeats,
                      "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
            record.update(bench_bare(config, batch_size, args.repeats))
            record["bare_env_steps_per_s"] = steps / record["bare_seconds"]
            if not args.no_pool:
                record.update(bench_pool(config, batch_size, args.repeats, workers))
                record["pool_env_steps_per_s"] = steps / record["pool_seconds"]
                record["pool_over_bare"] = record["pool_env_steps_per_s"] / record["bare_env_steps_per_s"]
            records.append(record)
            summary = {k: record[k] for k in record if k.endswith(("seconds", "per_s", "over_bare"))}
            print(json.dumps({"task": task, "batch_size": batch_size, **summary}), flush=True)
            write_records(args.out, records)  # after every record: a run cut short keeps what it measured
    return 0


if __name__ == "__main__":
    sys.exit(main())
