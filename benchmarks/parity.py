"""Parity per evaluation with the paper's library: QDax 0.5.0's PGA-ME beside this project's, on the same task,
batch size B, episode length T, CVT cells and evaluation budget, several seeds each.

    pip install -e ".[parity]"          # QDax 0.5.0: a benchmark-only extra, never imported by the package
    python -m benchmarks.parity --out benchmarks/results/parity_cpu.json                      # CPU sizes
    python -m benchmarks.parity --episode-length 1000 --evaluations 7680 --seeds 0 1 \\
        --out $OUT/parity_gpu.json                                                              # the paper's

QDax runs its PGA-ME as its example notebook does (`PGAMEConfig`'s TD3 settings: 300 critic steps a
generation, 100 PG steps, the same learning rates), with this project's B, T, cells, policy sizes and GA
sigmas, on brax's MJX backend with one start state per run (`create_brax_scoring_fn(deterministic=True)`).
This project runs `gacqd run --preset pga-me-original` (G = 150 x G_critic 2 = the same 300 critic steps).
Each run is its own process; the records file is rewritten after every run and runs already in it are
skipped, so a stopped benchmark continues where it was. The summary gives, at every common evaluation
count, each implementation's median over seeds and the ratio of the medians (this project / QDax) with its
spread: the smallest and largest ratio over every pairing of a seed of each.

Two things QDax 0.5.0 needs with brax 0.14, done here rather than in installed files: its emitters import
`qdax.tasks.brax.v1.envs.base_env`, whose package imports `brax.v1` (gone), so that module is aliased to
v2's; and its `FeetContactWrapper` finds feet by brax link names, which brax 0.14's MJX models leave empty
for the ant's feet, so feet contacts are read from the contacts of the task's foot geoms with the floor
(the geoms this project's tasks use; QDax's rule, distance <= 0).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

from services.run import metrics as M

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
IMPLEMENTATIONS = ("gacqd", "qdax")
METRICS = M.CURVES  # QDax's default_qd_metrics names them the same


def settings(args: argparse.Namespace) -> dict:
    return {"task": args.task, "batch_size": args.batch_size, "episode_length": args.episode_length,
            "cells": args.cells, "evaluations": args.evaluations, "iso_sigma": args.iso_sigma,
            "line_sigma": args.line_sigma, "critic_steps_per_generation": 300, "pg_steps": 100,
            "cvt_samples": 50_000}


# ---- this project --------------------------------------------------------------------------------


def run_gacqd(s: dict, seed: int) -> list[dict]:
    from services.common import config as cfg
    from services.run.run_dir import RunDirectory
    from services.run.session import execute

    overrides = [f"task.episode_length={s['episode_length']}", f"batch_size={s['batch_size']}",
                 f"archive.cvt_cells={s['cells']}", f"seed={seed}", f"budget.evaluations={s['evaluations']}",
                 f"variation.iso_sigma={s['iso_sigma']}", f"variation.line_sigma={s['line_sigma']}",
                 "checkpoint.every=1000000"]
    config = cfg.resolve("pga-me-original", overrides, task=s["task"])
    with tempfile.TemporaryDirectory(prefix="gacqd-parity-") as root:
        summary = execute(config, os.path.join(root, "run"), quiet=True)
        rows = RunDirectory(summary["run_dir"]).rows()
    return [{M.EVALUATIONS: r[M.EVALUATIONS], M.TIME: r[M.TIME], **{m: r[m] for m in METRICS}} for r in rows]


# ---- QDax 0.5.0 ----------------------------------------------------------------------------------


def _alias_qdax_v1() -> None:
    """QDax 0.5.0's emitters import `qdax.tasks.brax.v1.envs.base_env` for a type; its package needs brax.v1."""
    import importlib
    import types

    v2 = importlib.import_module("qdax.tasks.brax.v2.envs.base_env")
    for name in ("qdax.tasks.brax.v1", "qdax.tasks.brax.v1.envs"):
        sys.modules.setdefault(name, types.ModuleType(name))
    sys.modules["qdax.tasks.brax.v1.envs.base_env"] = v2


def _mjx_feet_contact_wrapper(foot_geom_names: tuple[str, ...]):
    """QDax's FeetContactWrapper, its feet the task's foot geoms and their contacts with the floor on MJX."""
    import jax.numpy as jnp
    import mujoco
    from qdax.tasks.brax.v2.wrappers.locomotion_wrappers import FeetContactWrapper

    class MJXFeetContactWrapper(FeetContactWrapper):
        def __init__(self, env, env_name: str):
            super().__init__(env, env_name)
            model = env.sys.mj_model
            ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name) for name in ("floor",) + foot_geom_names]
            if min(ids) < 0:
                raise ValueError(f"{env_name}: geoms {('floor',) + foot_geom_names} not all in the model: {ids}")
            self._floor, self._foot_geoms = ids[0], jnp.asarray(ids[1:])

        @property
        def descriptor_length(self) -> int:
            return len(self._foot_geoms)

        def _get_feet_contact(self, state):
            contact = state.pipeline_state._impl.contact
            feet = self._foot_geoms[:, None]
            pair = (((contact.geom1 == feet) & (contact.geom2 == self._floor))
                    | ((contact.geom2 == feet) & (contact.geom1 == self._floor)))
            return jnp.any(pair & (contact.dist <= 0)[None, :], axis=1).astype(jnp.float32)

    return MJXFeetContactWrapper


def run_qdax(s: dict, seed: int, seconds: float = float("inf")) -> list[dict]:
    """QDax's PGA-ME for `s["evaluations"]` (or until `seconds` after its compile): a row per generation, its
    time counted from the end of the compile of `init` and `update` (both compiled ahead)."""
    _alias_qdax_v1()
    import jax
    import jax.numpy as jnp
    import qdax.tasks.brax.v2 as environments
    from qdax.core.containers.mapelites_repertoire import compute_cvt_centroids
    from qdax.core.emitters.mutation_operators import isoline_variation
    from qdax.core.emitters.pga_me_emitter import PGAMEConfig, PGAMEEmitter
    from qdax.core.map_elites import MAPElites
    from qdax.core.neuroevolution.networks.networks import MLP
    from qdax.tasks.brax.v2.env_creators import create_brax_scoring_fn
    from qdax.utils.metrics import default_qd_metrics

    from evaluators.task_specs import TASKS

    task, T, B = s["task"], s["episode_length"], s["batch_size"]
    custom = environments._qdax_custom_envs[task]
    custom["wrappers"] = [_mjx_feet_contact_wrapper(TASKS[task].feet)]
    env = environments.create(task, episode_length=T, backend="mjx")
    key = jax.random.key(seed)
    policy = MLP(layer_sizes=(64, 64, env.action_size), kernel_init=jax.nn.initializers.lecun_uniform(),
                 final_activation=jnp.tanh)
    key, subkey = jax.random.split(key)
    init_variables = jax.vmap(policy.init)(jax.random.split(subkey, B), jnp.zeros((B, env.observation_size)))
    key, subkey = jax.random.split(key)
    scoring = create_brax_scoring_fn(env, policy, environments.descriptor_extractor[task], subkey,
                                     episode_length=T, deterministic=True)
    emitter = PGAMEEmitter(
        PGAMEConfig(env_batch_size=B, batch_size=256, proportion_mutation_ga=0.5, critic_hidden_layer_size=(256, 256),
                    critic_learning_rate=3e-4, greedy_learning_rate=3e-4, policy_learning_rate=1e-3, noise_clip=0.5,
                    policy_noise=0.2, discount=0.99, reward_scaling=1.0,
                    replay_buffer_size=max(1_000_000, B * T),  # QDax refuses a generation larger than its buffer
                    soft_tau_update=0.005, num_critic_training_steps=300, num_pg_training_steps=100,
                    policy_delay=2),
        policy_network=policy, env=env,
        variation_fn=functools.partial(isoline_variation, iso_sigma=s["iso_sigma"], line_sigma=s["line_sigma"]))
    metrics_fn = functools.partial(default_qd_metrics, qd_offset=environments.reward_offset[task] * T)
    map_elites = MAPElites(scoring_function=scoring, emitter=emitter, metrics_function=metrics_fn)
    key, subkey = jax.random.split(key)
    centroids = compute_cvt_centroids(num_descriptors=env.descriptor_length, num_init_cvt_samples=s["cvt_samples"],
                                      num_centroids=s["cells"], minval=0.0, maxval=1.0, key=subkey)
    key, subkey = jax.random.split(key)
    init = jax.jit(map_elites.init).lower(init_variables, centroids, subkey).compile()
    shapes = jax.eval_shape(map_elites.init, init_variables, centroids, subkey)
    update = jax.jit(map_elites.update).lower(shapes[0], shapes[1], subkey).compile()
    start = time.perf_counter()
    repertoire, emitter_state, metrics = init(init_variables, centroids, subkey)
    rows = []
    for generation in range(s["evaluations"] // B):
        if generation:
            key, subkey = jax.random.split(key)
            repertoire, emitter_state, metrics = update(repertoire, emitter_state, subkey)
        values = {m: float(v) for m, v in jax.device_get(metrics).items() if m in METRICS}
        rows.append({"evaluations": B * (generation + 1), "time": time.perf_counter() - start, **values})
        if rows[-1]["time"] >= seconds:
            break
    return rows


# ---- the comparison --------------------------------------------------------------------------------


def summarize(runs: list[dict]) -> list[dict]:
    """Per common evaluation count: each implementation's per-seed values and median, and per metric the
    ratio of the medians (gacqd / qdax) with the smallest and largest ratio over seed pairings."""
    by_impl = {impl: [r for r in runs if r["impl"] == impl] for impl in IMPLEMENTATIONS}
    if not all(by_impl.values()):
        return []
    counts = set.intersection(*({row["evaluations"] for row in r["rows"]} for r in runs))
    out = []
    for evaluations in sorted(counts):
        entry = {"evaluations": evaluations}
        for metric in METRICS:
            values = {impl: [next(row[metric] for row in r["rows"] if row["evaluations"] == evaluations)
                             for r in by_impl[impl]] for impl in IMPLEMENTATIONS}
            medians = {impl: float(np.median(v)) for impl, v in values.items()}
            pairs = [a / b for a in values["gacqd"] for b in values["qdax"] if b]
            entry[metric] = {"per_seed": values, "median": medians,
                             "ratio": medians["gacqd"] / medians["qdax"] if medians["qdax"] else None,
                             "ratio_range": [min(pairs), max(pairs)] if pairs else None}
        out.append(entry)
    return out


def report(record: dict) -> str:
    lines = [f"{'evaluations':>11}  {'QD-score gacqd':>15}  {'QD-score QDax':>14}  {'ratio':>6}  {'range':>13}  "
             f"{'coverage':>15}  {'max fitness':>17}"]
    for e in record["summary"]:
        q, c, f = e["qd_score"], e["coverage"], e["max_fitness"]
        lines.append(f"{e['evaluations']:>11,}  {q['median']['gacqd']:>15,.0f}  {q['median']['qdax']:>14,.0f}  "
                     f"{q['ratio']:>6.3f}  {q['ratio_range'][0]:>6.3f}-{q['ratio_range'][1]:<6.3f}  "
                     f"{c['median']['gacqd']:>6.1f} / {c['median']['qdax']:<6.1f}  "
                     f"{f['median']['gacqd']:>7.1f} / {f['median']['qdax']:<7.1f}")
    return "\n".join(lines)


def _installed(name: str) -> bool:
    from importlib import metadata

    try:
        metadata.version(name)
        return True
    except metadata.PackageNotFoundError:
        return False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="ant_uni")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--episode-length", type=int, default=100)
    p.add_argument("--cells", type=int, default=1024)
    p.add_argument("--evaluations", type=int, default=3072, help="per run (a multiple of the batch size)")
    p.add_argument("--iso-sigma", type=float, default=0.01)
    p.add_argument("--line-sigma", type=float, default=0.1)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--impl", choices=IMPLEMENTATIONS, nargs="+", default=list(IMPLEMENTATIONS))
    p.add_argument("--out", required=True, help="the records file (JSON), rewritten after every run")
    p.add_argument("--deadline", type=float, default=float("inf"),
                   help="seconds: a run still going then is stopped (and not recorded), none starts after it")
    p.add_argument("--one", nargs=2, metavar=("IMPL", "SEED"), help=argparse.SUPPRESS)  # a child process's run
    args = p.parse_args(argv)
    if args.evaluations % args.batch_size:
        p.error(f"--evaluations must be a multiple of --batch-size ({args.batch_size}), got {args.evaluations}")
    s = settings(args)
    if args.one:
        impl, seed = args.one[0], int(args.one[1])
        rows = (run_gacqd if impl == "gacqd" else run_qdax)(s, seed)
        with open(args.out, "w") as f:
            json.dump(rows, f)
        return 0

    from importlib import metadata

    from benchmarks.common import card_name, versions

    found = {name: metadata.version(name) for name in ("qdax", "brax") if _installed(name)}
    record = {"settings": s, "card": card_name(), "versions": {**versions(), **found}, "runs": []}
    if os.path.exists(args.out):
        with open(args.out) as f:
            previous = json.load(f)
        if previous.get("settings") != s:
            p.error(f"{args.out} holds runs of other settings: {previous.get('settings')}")
        record["runs"] = previous["runs"]
    done = {(r["impl"], r["seed"]) for r in record["runs"]}
    child_args = sys.argv[1:] if argv is None else list(argv)
    began = time.monotonic()
    took = {impl: 30.0 for impl in IMPLEMENTATIONS}  # seconds of the last run of each, for the deadline
    for seed in args.seeds:  # the implementations alternate, so a stopped benchmark has some of each
        for impl in args.impl:
            left = args.deadline - (time.monotonic() - began)
            if (impl, seed) in done:
                continue
            if left < 1.1 * took[impl]:
                print(f"parity: {impl} seed {seed} not started: {left:.0f} s left before the deadline", file=sys.stderr)
                continue
            start = time.perf_counter()
            with tempfile.NamedTemporaryFile(suffix=".json") as rows_file:
                child = subprocess.Popen([sys.executable, "-m", "benchmarks.parity", *child_args, "--one", impl,
                                          str(seed), "--out", rows_file.name], cwd=REPO)
                try:
                    code = child.wait(timeout=None if left == float("inf") else left)
                except subprocess.TimeoutExpired:
                    child.terminate()  # SIGTERM: a gacqd run stops its services
                    try:
                        child.wait(timeout=60)
                    except subprocess.TimeoutExpired:
                        child.kill()
                    print(f"parity: {impl} seed {seed} stopped at the deadline; not recorded", file=sys.stderr)
                    continue
                if code != 0:
                    print(f"parity: {impl} seed {seed} failed (exit {code}); going on", file=sys.stderr)
                    continue
                rows = json.load(open(rows_file.name))
            took[impl] = time.perf_counter() - start
            record["runs"].append({"impl": impl, "seed": seed, "seconds": took[impl], "rows": rows})
            record["summary"] = summarize(record["runs"])
            with open(args.out, "w") as f:
                json.dump(record, f, indent=1)
            last = rows[-1]
            print(f"parity: {impl} seed {seed}: {last['evaluations']} evaluations, QD-score {last['qd_score']:,.0f}, "
                  f"coverage {last['coverage']:.1f}%, max fitness {last['max_fitness']:.1f} "
                  f"({time.perf_counter() - start:.0f} s)", flush=True)
    if record.get("summary"):
        print(report(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
