"""Cluster mode on a real multi-node Ray cluster: a head and two worker nodes in network namespaces.

Every run is a `gacqd run --address` driver inside the head's namespace, with tiny episodes. The faults are
real: processes killed with SIGKILL by their ids (a node's raylet and workers, the learner, the archive
server, the driver), and each run must finish with every generation and the exact evaluation count.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import psutil
import pytest
from cluster import NamespaceCluster, kill_tree, netns_available

from archive_store.store import ArchiveStore
from services.run.run_dir import RunDirectory

REASON = netns_available()
pytestmark = pytest.mark.skipif(REASON is not None, reason=f"no network namespaces here: {REASON}")

B, T = 8, 10
TINY = [f"task.episode_length={T}", f"batch_size={B}", "archive.cvt_cells=32", "learner.num_loops=3",
        "learner.pg_steps=3", "learner.replay_capacity=5000", "learner.minibatch_size=32",
        "learner.actor_critic.critic_hidden=[32, 32]",
        "evaluation.num_workers=2", "budget.evaluations=0"]


@pytest.fixture(scope="module")
def cluster():
    with NamespaceCluster(workers=2, head_cpus=1, worker_cpus=2) as c:
        yield c


def _settings(extra: list[str] = ()) -> list[str]:
    return [a for s in [*TINY, *extra] for a in ("--set", s)]


def _gacqd(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


class Run:
    """A `gacqd` driver in node 0's namespace, its output in a file."""

    def __init__(self, cluster: NamespaceCluster, args: list[str], log_path: str):
        self.log_path = log_path
        self.log_file = open(log_path, "w")
        self.proc = subprocess.Popen(cluster.command(0, _gacqd(*args)), env=cluster.env(), stdout=self.log_file,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def output(self) -> str:
        with open(self.log_path) as f:
            return f.read()

    def wait_for(self, what, timeout: float = 600) -> None:
        deadline = time.monotonic() + timeout
        while not what():
            assert self.proc.poll() is None, f"the run ended early:\n{self.output()[-4000:]}"
            assert time.monotonic() < deadline, f"timed out:\n{self.output()[-4000:]}"
            time.sleep(0.1)

    def finish(self, timeout: float = 600) -> str:
        try:
            assert self.proc.wait(timeout=timeout) == 0, self.output()[-6000:]
        finally:
            kill_tree(self.proc.pid)
            self.log_file.close()
        return self.output()


def _check_complete(run_dir: str, generations: int) -> list[dict]:
    rows = RunDirectory(run_dir).rows()
    assert [r["generation"] for r in rows] == list(range(generations))
    assert [r["evaluations"] for r in rows] == [B * (g + 1) for g in range(generations)]
    checkpoint = RunDirectory(run_dir).load_checkpoint()[0]
    assert checkpoint["generation"] == generations and checkpoint["evaluations"] == generations * B
    return rows


def _placed(output: str) -> dict[str, object]:
    workers = {int(w): (int(pid), node) for w, pid, node in
               re.findall(r"evaluator worker (\d+): pid (\d+) on node ([0-9a-f]+)", output)}
    learner = re.findall(r"learner: pid (\d+) on node ([0-9a-f]+)", output)
    return {"workers": workers, "learner": (int(learner[0][0]), learner[0][1]) if learner else None}


class ArchiveServer:
    """`gacqd archive serve` on the head's address with a token, in node 0's namespace; `kill` and `start`
    again on the same directory."""

    def __init__(self, cluster: NamespaceCluster, tmp_path, settings: list[str]):
        self.cluster, self.tmp_path, self.starts = cluster, tmp_path, 0
        self.token, self.port = "archive-secret", 50700 + os.getpid() % 200
        self.address = f"{cluster.host(0)}:{self.port}"
        self.argv = ["archive", "serve", "--dir", str(tmp_path / "archive"), "--preset", "pga-me-td3", "--host",
                     cluster.host(0), "--port", str(self.port), "--token", self.token, *settings]
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        log_path = self.tmp_path / f"archive-{self.starts}.log"
        self.starts += 1
        self.proc = subprocess.Popen(self.cluster.command(0, _gacqd(*self.argv)), env=self.cluster.env(),
                                     stdout=subprocess.PIPE, stderr=open(log_path, "w"), text=True,
                                     start_new_session=True)
        assert self.proc.stdout.readline().startswith("listening"), log_path.read_text()

    def kill(self) -> None:
        kill_tree(self.proc.pid)
        self.proc.wait(timeout=30)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(timeout=60)


def test_the_coordinator_a_node_the_learner_and_the_archive_server_lost_in_one_run(cluster, tmp_path):
    """One run on the cluster, an external archive service (token, on the head's address), four faults in turn:

    1. the driver killed with SIGKILL (its actors go with it): `gacqd resume --address` on the same cluster;
    2. worker node 2's raylet and workers killed by their ids: Ray restarts its evaluator on node 1, whose share
       runs again;
    3. the learner's process killed: Ray restarts it and the coordinator gives it the last checkpoint and
       trains it again on the generations since (tests/test_exact_resume.py: to the undisturbed run's end);
    4. the archive server killed and started again on its directory: the coordinator waits for it and retries
       its request under the same id.

    Evaluators land one on each worker node; every generation completes, none is counted twice, the archive
    holds one insert per generation at most, and each fault has its one log line."""
    run_dir, generations = str(tmp_path / "run"), 30
    extra = ["pipeline=sync", "checkpoint.every=4"]
    server = ArchiveServer(cluster, tmp_path, _settings())
    services = ["--address", cluster.address, "--archive", server.address, "--token", server.token]
    rows = lambda: len(RunDirectory(run_dir).rows())  # noqa: E731
    server.start()
    try:
        run = Run(cluster, ["run", "--preset", "pga-me-td3", *services, "--generations", str(generations),
                            "--run-dir", run_dir, "--quiet", *_settings(extra)], str(tmp_path / "run.log"))
        run.wait_for(lambda: rows() >= 6)  # past the first checkpoint (generation 4)
        kill_tree(run.proc.pid)  # 1. the coordinator
        run.proc.wait(timeout=30)
        run.log_file.close()
        nodes = cluster.node_ids()
        assert sorted(nodes[node] for _, node in _placed(run.output())["workers"].values()) == [1, 2]

        run = Run(cluster, ["resume", run_dir, *services, "--quiet"], str(tmp_path / "resume.log"))
        resumed_at = rows()
        run.wait_for(lambda: rows() >= resumed_at + 2)
        placed = _placed(run.output())
        assert sorted(nodes[node] for _, node in placed["workers"].values()) == [1, 2]
        on_node_2 = [w for w, (_, node) in placed["workers"].items() if nodes[node] == 2]
        cluster.kill_node(2)  # 2. a worker node
        killed_at = rows()
        run.wait_for(lambda: rows() >= killed_at + 4)  # going on without node 2
        learner_pid = placed["learner"][0]
        os.kill(learner_pid, signal.SIGKILL)  # 3. the learner
        run.wait_for(lambda: "the learner was lost" in run.output())
        lost_at = rows()
        run.wait_for(lambda: rows() >= lost_at + 2)
        server.kill()  # 4. the archive server
        time.sleep(3)  # the run's next insert or select fails meanwhile
        server.start()
        output = run.finish()
    finally:
        cluster.restart_node(2)
        server.stop()
    assert re.search(r"resuming \S+ at generation (4|8|12) ", output), output[-4000:]  # from a checkpoint, not afresh
    rows = _check_complete(run_dir, generations)
    node_1 = [n for n, i in nodes.items() if i == 1][0]
    lost = re.findall(r"evaluator worker (\d+) was lost \(pid (\d+) on node [0-9a-f]+\) and restarted by Ray "
                      r"\(pid \d+ on node ([0-9a-f]+)\); its share of the batch was evaluated again", output)
    assert [(int(w), int(pid)) for w, pid, _ in lost] == [(on_node_2[0], placed["workers"][on_node_2[0]][0])]
    assert node_1.startswith(lost[0][2])  # restarted on the node left

    learner = re.findall(r"the learner was lost at generation (\d+) \(\w+\); Ray restarted it with the checkpoint of "
                         r"generation (\d+), and it is trained again on the (\d+) generations since", output)
    assert len(learner) == 1, output[-4000:]
    at, checkpoint, since = map(int, learner[0])
    assert checkpoint % 4 == 0 and checkpoint <= at and since == at - checkpoint
    assert not psutil.pid_exists(learner_pid)

    assert re.search(r"the archive service at \S+ is unreachable \(UNAVAILABLE\); retrying \w+ as the same request",
                     output), output[-4000:]
    assert re.search(r"the archive service at \S+ answered again after [\d.]+ s", output)
    store = ArchiveStore(str(tmp_path / "archive"))
    try:
        run_id = RunDirectory(run_dir).open()[1]["run_id"]
        assert store.seq == len(store.recent) <= generations  # one insert per generation at most, none twice
        assert set(store.recent) <= {f"{run_id}:{g}" for g in range(generations)}
        assert store.archive.num_elites == rows[-1]["num_elites"]
    finally:
        store.close()
