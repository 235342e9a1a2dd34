"""Learner throughput at the paper's sizes: critic steps/s, vary(64 parents x 100 steps), train() at several G.

    python -m benchmarks.learner --out benchmarks/results/learner.json

Per algorithm (td3, sac, droq, crossq) and task (ant_uni, humanoid_uni observation and action sizes): critics
[256, 256] (CrossQ's [2048, 2048], its preset's), policy [64, 64], transition batch 256, a 1e6-row replay
buffer holding 200k random rows.
Every timed call is the program a run compiles: G, G_critic and G_actor static (a learner of that config's
`train()`, as `LearnerService.train` calls it), not a run-time loop count.
`critic_steps_per_s`: critic updates alone (G loops of G_critic = 10, G_actor = 0). `vary_64x100_ms`: 64
parents x 100 PG steps, vmapped. `train_ms`: one `train()` call of G loops x (G_critic=2, G_actor=1). Times
are medians of 3 after a warm-up (train at G=25,000: one run).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax
import numpy as np

from benchmarks.common import card_name, median_seconds, versions, write_records
from learner.config import ActorCriticConfig, LearnerConfig
from learner.gac import Learner
from learner.replay import Batch
from learner.runtime.cluster import use_compilation_cache

SIZES = {"ant_uni": (27, 8), "humanoid_uni": (276, 17)}
CRITIC_HIDDEN = {"crossq": (2048, 2048)}  # the paper's widths: CrossQ's own, the others' 256



def bench(algorithm: str, task: str, unroll: int, rows: int, repeats: int, loops: int = 500,
          critic_only: bool = False) -> dict:
    obs_size, action_size = SIZES[task]
    critic_hidden = CRITIC_HIDDEN.get(algorithm, (256, 256))

    def learner(num_loops: int, critic_steps: int = 2, actor_steps: int = 1) -> Learner:
        ac = ActorCriticConfig(algorithm, critic_hidden=critic_hidden)
        return Learner(LearnerConfig(ac, num_loops=num_loops, critic_steps=critic_steps,
                                     actor_steps=actor_steps, unroll=unroll), obs_size, action_size)

    base = learner(150)
    holder = {"state": base.init(jax.random.PRNGKey(0))}
    rng = np.random.default_rng(0)
    batch = Batch(rng.normal(size=(rows, obs_size)).astype(np.float32),
                  rng.uniform(-1, 1, (rows, action_size)).astype(np.float32), rng.normal(size=rows).astype(np.float32),
                  rng.normal(size=(rows, obs_size)).astype(np.float32), np.zeros(rows, np.float32))
    holder["state"] = base.add(holder["state"], batch, np.ones(rows, bool))

    def train(program: Learner):  # the static-G program a run of this config compiles
        holder["state"], metrics = program.train(holder["state"])
        jax.block_until_ready(metrics)

    critic = learner(loops, critic_steps=10, actor_steps=0)
    critic_s = median_seconds(lambda: train(critic), repeats)
    common = {"algorithm": algorithm, "task": task, "card": card_name(), "critic_steps_per_s": loops * 10 / critic_s,
              "unroll": unroll, "presample": True, "static_G": True, "batch_size": 256,
              "prng": jax.config.jax_default_prng_impl,
              "xla_flags": os.environ.get("XLA_FLAGS", ""), "critic_hidden": list(critic_hidden), "replay_rows": rows,
              "versions": versions(), "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if critic_only:
        return common
    parents = base.policy.init_genotypes(jax.random.PRNGKey(1), 64)
    vary = lambda: jax.block_until_ready(base.vary(holder["state"], parents, jax.random.PRNGKey(2)))  # noqa: E731
    vary_s = median_seconds(vary, repeats)
    train_ms = {}
    for g in (150, 2500, 25000):
        program = learner(g)
        train_ms[str(g)] = 1e3 * median_seconds(lambda p=program: train(p), 1 if g >= 25000 else repeats)
    return {**common, "vary_64x100_ms": 1e3 * vary_s, "train_ms": train_ms}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algorithms", nargs="+", default=["td3", "sac", "droq", "crossq"])
    parser.add_argument("--tasks", nargs="+", default=list(SIZES), choices=list(SIZES))
    parser.add_argument("--unroll", type=int, default=LearnerConfig.unroll, help="unrolling of the critic-step scan")
    parser.add_argument("--rows", type=int, default=200_000, help="random transitions in the replay buffer")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--critic-loops", type=int, default=500, help="x 10 critic steps for critic_steps_per_s")
    parser.add_argument("--prng", default="threefry2x32", choices=["threefry2x32", "rbg", "unsafe_rbg"],
                        help="JAX's PRNG implementation (a speed variant; rbg is cheaper on GPUs)")
    parser.add_argument("--critic-only", action="store_true", help="measure critic steps/s only")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    jax.config.update("jax_default_prng_impl", args.prng)
    use_compilation_cache()
    records = []
    for task in args.tasks:
        for algorithm in args.algorithms:
            record = bench(algorithm, task, args.unroll, args.rows, args.repeats, args.critic_loops,
                           args.critic_only)
            print(json.dumps({k: record.get(k) for k in ("algorithm", "task", "critic_steps_per_s", "vary_64x100_ms",
                                                         "train_ms")}), flush=True)
            records.append(record)
            write_records(args.out, records)
    return 0


if __name__ == "__main__":
    sys.exit(main())
