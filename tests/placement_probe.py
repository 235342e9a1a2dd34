"""Run by tests/test_placement.py in its own process: a local Ray that declares GPUS GPUs (none need
exist), the run's services placed on them, and what each actor was given printed as JSON."""

from __future__ import annotations

import json
import sys
import tempfile

from learner.runtime.cluster import start_local_ray
from services.common import config as cfg
from services.run.pipelines import pipeline_of
from services.run.processes import Services
from services.run.run_dir import RunDirectory

gpus, workers = float(sys.argv[1]), int(sys.argv[2])
start_local_ray(num_cpus=workers + 2, num_gpus=gpus, log_to_driver=False)
config = cfg.resolve("pga-me-td3", ["task.episode_length=10", "batch_size=8", "archive.cvt_cells=32",
                                    f"evaluation.num_workers={workers}", "learner.replay_capacity=1000",
                                    "pipeline=sync"])
with tempfile.TemporaryDirectory() as folder:
    run = RunDirectory(folder)
    run.create(config)
    services = Services(config, run, pipeline_of(config))
    try:
        import ray

        print(json.dumps({"learner": ray.get(services.learner.gpu_ids.remote()),
                          "workers": services.pool.worker_gpu_ids(), "worker_gpus": services.pool.gpus_per_worker}))
    finally:
        services.close()
