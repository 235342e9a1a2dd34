"""The per-generation hot paths, timed in this process: to compare two versions of the code on one machine.

    python -m benchmarks.hot_paths --label after --out after.json            # from a checkout's root
    (cd OTHER_CHECKOUT && python /path/to/benchmarks/hot_paths.py --label before --out before.json)

    rollout    the fixed rollout, ant_uni, B = 32, T = 100 (bare: on the device, to block_until_ready)
    generation one generation as one program, ant_uni, B = 32, T = 100, G = 50 (select, vary, rollout, insert,
               replay, the learner's loops)
    train      the learner's train(): TD3 at ant sizes, G = 50 loops of 2 critic + 1 actor steps, batch 256
    archive    an archive store's insert of 128 ant genotypes (journal fsync on) then select of 128

Each is the median of `--repeats` timed calls after a warm-up (compilation not included).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile

import jax
import numpy as np

from benchmarks.common import median_seconds


def rollout(repeats: int) -> float:
    from evaluators.rollout import EvaluatorConfig, build_evaluator, policy_keys

    evaluator = build_evaluator(EvaluatorConfig("ant_uni", episode_length=100))
    genotypes = np.asarray(evaluator.policy.init_genotypes(jax.random.PRNGKey(0), 32))
    keys = policy_keys(jax.random.PRNGKey(1), 32)
    return median_seconds(lambda: jax.block_until_ready(evaluator(genotypes, keys)), repeats)


def generation(repeats: int) -> float:
    """One generation as one program (`evaluators.generation`): ant_uni, B = 32, T = 100, 1,024 CVT cells, TD3's
    G = 50 loops and PG variation of 15 parents x 100 steps; the program as a run compiles it (`spec.program()`:
    its trace kept on disk where $GACQD_TRACED_PROGRAMS names a folder, the exported module then run)."""
    from archive_store import mirror as mirrors
    from archive_store.tessellation import CVT
    from evaluators.generation import GenerationSpec, initial_state
    from evaluators.rollout import EvaluatorConfig, build_episode
    from learner.config import ActorCriticConfig, LearnerConfig
    from learner.emitters import Emitters, batch_split
    from learner.gac import Learner
    from learner.runtime.programs import compiled

    episode = build_episode(EvaluatorConfig("ant_uni", episode_length=100, start_key=(0, 1)))
    learner = Learner(LearnerConfig(ActorCriticConfig("td3"), num_loops=50, replay_capacity=100_000), 27, 8)
    emitters = Emitters(episode.policy, batch_split(32, 0.5, True), 0.01, 0.1, learner)
    spec = GenerationSpec(episode, emitters, mirrors.DeviceCells.of(CVT(1024, 4, seed=0)), 0.0, 50, start_key=(0, 1))
    mirror = mirrors.empty(1024, episode.policy.genotype_size, 4)
    state = initial_state(spec, mirror, learner.init(jax.random.PRNGKey(0)), 0, 0)
    program = compiled(spec.program(), state)
    holder = {"state": state}

    def step():
        holder["state"], report = program(holder["state"])
        jax.block_until_ready(report)

    return median_seconds(step, repeats)


def train(repeats: int) -> float:
    from learner.config import ActorCriticConfig, LearnerConfig
    from learner.gac import Learner
    from learner.replay import Batch

    learner = Learner(LearnerConfig(ActorCriticConfig("td3"), num_loops=50, replay_capacity=100_000), 27, 8)
    state = learner.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    rows = 20_000
    batch = Batch(rng.normal(size=(rows, 27)).astype(np.float32), rng.uniform(-1, 1, (rows, 8)).astype(np.float32),
                  rng.normal(size=rows).astype(np.float32), rng.normal(size=(rows, 27)).astype(np.float32),
                  np.zeros(rows, np.float32))
    holder = {"state": learner.add(state, batch, np.ones(rows, bool))}

    def step():
        holder["state"], metrics = learner.train(holder["state"])
        jax.block_until_ready(metrics)

    return median_seconds(step, repeats)


def archive(repeats: int) -> float:
    from archive_store.store import ArchiveStore
    from archive_store.tessellation import CVT

    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as directory:
        store = ArchiveStore.create(directory, CVT(1024, 4, seed=0), 6472)
        count = {"g": 0}

        def insert_select():
            g = count["g"] = count["g"] + 1
            fitness = (rng.normal(size=128) + 0.02 * g).astype(np.float32)
            store.insert(f"r{g}", rng.normal(size=(128, 6472)).astype(np.float32), fitness,
                         rng.uniform(size=(128, 4)).astype(np.float32))
            store.archive.rows(store.archive.select(128, rng), genotypes=True)

        seconds = median_seconds(insert_select, repeats)
        store.close()
    return seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--label", required=True)
    p.add_argument("--repeats", type=int, default=7)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    record = {"label": args.label, "repeats": args.repeats}
    for name, fn in (("rollout", rollout), ("generation", generation), ("train", train), ("archive", archive)):
        record[f"{name}_seconds"] = fn(args.repeats)
        print(f"{args.label}: {name} {record[f'{name}_seconds'] * 1000:.1f} ms", file=sys.stderr, flush=True)
    with open(args.out, "w") as f:
        json.dump(record, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
