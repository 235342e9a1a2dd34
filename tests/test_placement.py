"""GPU placement through real Ray on a machine without GPUs: Ray is told it has some, and hands them out.

The learner must get a GPU of its own once there are two or more, the evaluator workers the others
(whole ones while there are enough, shares otherwise); on one GPU everything shares it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

PROBE = os.path.join(os.path.dirname(__file__), "placement_probe.py")


def _placement(gpus: int, workers: int) -> dict:
    result = subprocess.run([sys.executable, PROBE, str(gpus), str(workers)], capture_output=True, text=True,
                            timeout=600, env={**os.environ, "PYTHONPATH": os.path.dirname(os.path.dirname(PROBE))})
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("gpus,workers", [(4, 3), (2, 2)])
def test_learner_on_its_own_gpu_and_evaluators_on_the_rest(gpus, workers):
    placed = _placement(gpus, workers)
    learner = placed["learner"]
    assert len(learner) == 1
    worker_gpus = [ids for ids in placed["workers"]]
    assert all(len(ids) == 1 and ids != learner for ids in worker_gpus)
    if gpus - 1 >= workers:  # a whole GPU each, all different
        assert placed["worker_gpus"] == 1.0 and len({ids[0] for ids in worker_gpus}) == workers
    else:  # the workers share the GPUs that are not the learner's
        assert placed["worker_gpus"] == (gpus - 1) / workers


def test_one_gpu_is_shared():
    placed = _placement(1, 2)
    assert placed["learner"] == [0] and placed["workers"] == [[0], [0]] and placed["worker_gpus"] == 0.25
