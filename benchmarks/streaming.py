"""Streaming evaluator throughput: evaluations/s through N episode slots, beside the fixed [B, T] rollout.

    python -m benchmarks.streaming --tasks ant_uni humanoid_uni --slots 128 1024 4096 --chunk 25 \
        --episode-length 1000 --out benchmarks/results/streaming.json

For each task and N: random policies (an early generation's: they fall within tens of steps), a warm-up
stream of N of them, then a timed stream of max(2N, 512) (`evaluations_per_s`: the whole finite batch,
its drain included) and the rate while the queue still feeds every free slot (`steady_evaluations_per_s`,
what a continuous pipeline would see); beside them the fixed rollout of the same policies in batches of
128 and of N. A record is written after each configuration, and configurations
past `--deadline` seconds are left out (so a device call always returns what it measured).
"""

from __future__ import annotations

import argparse
import sys
import time

import jax
import numpy as np

from benchmarks.common import card_name, versions, write_records


def fixed_seconds(evaluator, genotypes: np.ndarray, keys: np.ndarray, batch_size: int) -> float:
    """Seconds for the fixed rollout of all `genotypes` in batches of `batch_size` (compiled first)."""
    jax.block_until_ready(evaluator(genotypes[:batch_size], keys[:batch_size]))
    start = time.perf_counter()
    for lo in range(0, len(genotypes) - batch_size + 1, batch_size):
        jax.block_until_ready(evaluator(genotypes[lo:lo + batch_size], keys[lo:lo + batch_size]))
    return time.perf_counter() - start


def steady_rate(streaming, genotypes: np.ndarray, keys: np.ndarray) -> float:
    """Evaluations/s while the queue still feeds every free slot: a continuous stream's rate, without the
    drain at the end of a finite batch (where the last, longest episodes run in otherwise idle slots)."""
    streaming.submit(np.arange(len(genotypes)), genotypes, keys)
    start = last = time.perf_counter()
    finished = 0
    while streaming.queued or streaming.running:
        done, _, _ = streaming.advance()
        if streaming.queued:
            finished, last = finished + len(done.ids), time.perf_counter()
    return finished / (last - start) if last > start else float("nan")


def bench(task_name: str, slots: int, chunk: int, episode_length: int, with_rows: bool) -> dict:
    from evaluators.rollout import EvaluatorConfig, build_evaluator, policy_keys
    from evaluators.streaming import StreamingEvaluator

    evaluator = build_evaluator(EvaluatorConfig(task_name, episode_length=episode_length))
    streaming = StreamingEvaluator(evaluator.episode, slots, chunk)
    compile_s = streaming.compile()
    n = max(2 * slots, 512)
    genotypes = np.asarray(evaluator.policy.init_genotypes(jax.random.PRNGKey(0), n + slots))
    keys = policy_keys(jax.random.PRNGKey(1), n + slots)
    print(f"{task_name} N={slots}: chunk compiled in {compile_s:.1f} s", file=sys.stderr, flush=True)
    streaming.evaluate(genotypes[n:], keys[n:], keep_rows=False)  # warm-up
    start = time.perf_counter()
    out = streaming.evaluate(genotypes[:n], keys[:n], keep_rows=False)
    seconds = time.perf_counter() - start
    record = {"task": task_name, "slots": slots, "chunk": chunk, "episode_length": episode_length,
              "policies": n, "seconds": seconds, "evaluations_per_s": n / seconds, "compile_seconds": compile_s,
              "chunks": out.chunks, "mean_episode_length": float(np.mean(out.evaluation.episode_lengths)),
              "slot_occupancy": out.env_steps / out.slot_steps, "substep_unroll": evaluator.episode.substep_unroll,
              "steady_evaluations_per_s": steady_rate(streaming, genotypes[:n], keys[:n])}
    print(record, file=sys.stderr, flush=True)
    if with_rows:  # the chunks' transitions brought to the host as well
        start = time.perf_counter()
        streaming.evaluate(genotypes[:n], keys[:n], keep_rows=True)
        record["evaluations_per_s_with_rows"] = n / (time.perf_counter() - start)
    for batch in sorted({128, slots}):
        if batch <= n:
            record[f"fixed_b{batch}_evaluations_per_s"] = (n // batch * batch) / fixed_seconds(
                evaluator, genotypes[:n], keys[:n], batch)
    return record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=["ant_uni", "humanoid_uni"])
    parser.add_argument("--slots", nargs="+", type=int, default=[128, 1024, 4096])
    parser.add_argument("--chunk", type=int, default=25)
    parser.add_argument("--episode-length", type=int, default=1000)
    parser.add_argument("--with-rows", action="store_true", help="also time the stream with its transitions")
    parser.add_argument("--deadline", type=float, default=float("inf"),
                        help="seconds; later configurations are skipped")
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    start, records = time.perf_counter(), []
    meta = {"card": card_name(), "versions": versions(), "backend": jax.default_backend()}
    for task in args.tasks:
        for slots in args.slots:
            if time.perf_counter() - start > args.deadline:
                print(f"skipped {task} N={slots}: past the deadline", file=sys.stderr)
                continue
            try:
                record = {**bench(task, slots, args.chunk, args.episode_length, args.with_rows), **meta}
            except Exception as err:  # noqa: BLE001 - a part that fails (memory, say) leaves the others' results
                record = {"task": task, "slots": slots, "error": f"{type(err).__name__}: {err}", **meta}
            records.append(record)
            print({k: v for k, v in record.items() if k not in ("versions",)}, flush=True)
            write_records(args.out, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
