"""What one critic update costs, by the compiled program: FLOPs and bytes (XLA's cost analysis), HLO ops, and
seconds on this machine; and the steps/s the device's peak would bound it to.

    python -m benchmarks.critic_cost --out benchmarks/results/critic_cost_cpu.json

Per configuration: TD3's critic update at [256, 256] and CrossQ's at [2048, 2048] (its preset's) and at [256,
256], ant_uni's sizes (27 observations, 8 actions), a minibatch of 256; one `update_critic` jitted alone, its
median seconds over `--repeats` calls after a warm-up. `--peak-tflops` (default: an H100's dense FP32, 67)
turns FLOPs into the steps/s a device of that peak could at most run.
"""

from __future__ import annotations

import argparse
import collections
import re

import jax
import numpy as np

from benchmarks.common import card_name, median_seconds, versions, write_records
from learner.config import ActorCriticConfig
from learner.gac import make_actor_critic
from learner.replay import Batch

CONFIGS = {"td3_256": ("td3", (256, 256)), "crossq_2048": ("crossq", (2048, 2048)),
           "crossq_256": ("crossq", (256, 256))}
OBS, ACT, MINIBATCH = 27, 8, 256


def cost(name: str, repeats: int, peak_tflops: float) -> dict:
    algorithm, hidden = CONFIGS[name]
    ac = make_actor_critic(ActorCriticConfig(algorithm, critic_hidden=hidden), OBS, ACT)
    state = ac.init(jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    batch = Batch(*(np.asarray(x, np.float32) for x in (
        rng.normal(size=(MINIBATCH, OBS)), rng.uniform(-1, 1, (MINIBATCH, ACT)), rng.normal(size=MINIBATCH),
        rng.normal(size=(MINIBATCH, OBS)), np.zeros(MINIBATCH))))
    key = jax.random.PRNGKey(1)
    lowered = jax.jit(ac.update_critic).lower(state, batch, key)
    compiled = lowered.compile()
    analysis = compiled.cost_analysis()
    analysis = analysis[0] if isinstance(analysis, list) else analysis
    ops = collections.Counter(re.findall(r"= \S+ (\w[\w-]*)\(", compiled.as_text()))
    holder = {"state": state}

    def step():
        holder["state"], metrics = compiled(holder["state"], batch, key)
        jax.block_until_ready(metrics)

    step()
    seconds = median_seconds(step, repeats)
    flops = float(analysis.get("flops", 0.0))
    return {"config": name, "algorithm": algorithm, "critic_hidden": list(hidden), "minibatch": MINIBATCH,
            "flops": flops, "bytes_accessed": float(analysis.get("bytes accessed", 0.0)),
            "hlo_ops": sum(ops.values()), "dots": ops.get("dot", 0) + ops.get("convolution", 0),
            "fusions": ops.get("fusion", 0), "seconds": seconds, "steps_per_s": 1.0 / seconds,
            "achieved_gflops": flops / seconds / 1e9, "peak_tflops": peak_tflops,
            "peak_bound_steps_per_s": peak_tflops * 1e12 / flops if flops else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--peak-tflops", type=float, default=67.0, help="the device's dense FP32 peak")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    records = []
    for name in args.configs:
        record = {"benchmark": "critic_cost", "card": card_name(), "backend": jax.default_backend(),
                  "versions": versions(), **cost(name, args.repeats, args.peak_tflops)}
        print({k: v for k, v in record.items() if k != "versions"}, flush=True)
        records.append(record)
    write_records(args.out, records)


if __name__ == "__main__":
    main()
