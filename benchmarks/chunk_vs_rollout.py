"""The streaming chunk beside the fixed rollout: seconds per slot-step at B = N, on this machine.

    python -m benchmarks.chunk_vs_rollout --task ant_uni --sizes 32 128 --chunk 25 --episode-length 1000 \
        --repeats 5 --out benchmarks/results/chunk_vs_rollout_cpu.json

For each N: the fixed [N, T] rollout (every slot steps T times, fallen or not) and a streaming evaluator of
N slots kept fed (its queue never runs dry), each timed as the median of `--repeats` calls after a warm-up.
Episodes start from one fixed start state, as a run's do by default (`--start random`: each from its own
key's; a streaming refill then resets every slot at the steps where one was freed). Two kinds of policies:
`calm` (zero genotypes: few episodes end inside the timed chunks) and `random` (an early generation's: they
fall within tens of steps, so slots are refilled inside most chunks). `ratio` is the chunk's seconds per
slot-step over the rollout's (1.0: a slot-step of the stream costs what a step of the fixed rollout costs);
with calm policies both do nearly the same physics, so it is the streaming machinery's own cost. With random
ones the rollout steps mostly fallen robots, the chunk mostly fresh ones (the physics of the two differs),
and `ratio_per_episode_step` compares the seconds per step of an episode (the slot-steps that were not
idle: `rollout_valid_share`, `chunk_valid_share`).
"""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from benchmarks.common import card_name, median_seconds, versions, write_records


def measure(task: str, n: int, chunk: int, episode_length: int, repeats: int, kind: str, start: str) -> dict:
    from evaluators.rollout import EvaluatorConfig, build_evaluator, policy_keys
    from evaluators.streaming import StreamingEvaluator

    # a run's fixed start state (the default: task.start = "fixed"), or each episode's own
    start_key = tuple(np.asarray(jax.random.PRNGKey(2), np.uint32).tolist()) if start == "fixed" else None
    evaluator = build_evaluator(EvaluatorConfig(task, episode_length=episode_length, start_key=start_key))
    count = n * (repeats + 3) * 2  # more episodes than the timed chunks can finish (random ones: ~3 per slot)
    genotypes = np.asarray(evaluator.policy.init_genotypes(jax.random.PRNGKey(0), count), np.float32)
    if kind == "calm":
        genotypes = np.zeros_like(genotypes)
    keys = policy_keys(jax.random.PRNGKey(1), count)
    rollout = median_seconds(lambda: jax.block_until_ready(evaluator(genotypes[:n], keys[:n])), repeats)
    lengths = jax.device_get(evaluator(genotypes[:n], keys[:n])[0].episode_lengths)
    stream = StreamingEvaluator(evaluator.episode, n, chunk, start_key=start_key)
    stream.compile()
    stream.submit(np.arange(count), genotypes, keys)
    valid = []  # the share of the chunk's slot-steps that were steps of an episode, per call

    def advance():
        rows = stream.advance()[1]
        rows = rows[0] if isinstance(rows, list) else rows  # one chunk's rows (a list of them since 4297024)
        valid.append(float(np.mean(jax.device_get(rows.valid))))

    chunk_seconds = median_seconds(advance, repeats)
    per_rollout, per_chunk = rollout / (n * episode_length), chunk_seconds / (n * chunk)
    rollout_valid, chunk_valid = float(np.sum(lengths)) / (n * episode_length), float(np.mean(valid))
    return {"task": task, "slots": n, "chunk": chunk, "episode_length": episode_length, "policies": kind,
            "start": start,
            "rollout_seconds": rollout, "chunk_seconds": chunk_seconds, "rollout_slot_step_us": per_rollout * 1e6,
            "chunk_slot_step_us": per_chunk * 1e6, "ratio": per_chunk / per_rollout,
            "rollout_valid_share": rollout_valid, "chunk_valid_share": chunk_valid,
            "ratio_per_episode_step": (per_chunk / chunk_valid) / (per_rollout / rollout_valid)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="ant_uni")
    p.add_argument("--sizes", type=int, nargs="+", default=[32, 128])
    p.add_argument("--chunk", type=int, default=25)
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--start", default="fixed", choices=["fixed", "random"],
                   help="every episode from the run's one start state (task.start's default) or from its own")
    p.add_argument("--label", default="")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    records = []
    for n in args.sizes:
        for kind in ("calm", "random"):
            record = {"label": args.label, "card": card_name(), **versions(),
                      **measure(args.task, n, args.chunk, args.episode_length, args.repeats, kind, args.start)}
            print(record, file=sys.stderr, flush=True)
            records.append(record)
            write_records(args.out, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
