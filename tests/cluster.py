"""A multi-node Ray cluster on one machine: each node in its own network namespace, on its own address.

    with NamespaceCluster(worker_cpus=2) as cluster:       # a head and two worker nodes
        subprocess.run(cluster.command(0, ["gacqd", "run", "--address", cluster.address, ...]))
        cluster.kill_node(2)                               # its raylet and workers, by their ids

The namespaces are the project's own test hosts: a switch namespace holds a bridge, and every node
namespace a veth pair's end on 10.87.X.Y/24 (X from this process's id, so two test sessions do not meet).
Nothing is added to the machine's own network namespace. Ray runs with token authentication; each node has
its own temp folder. `stop()` kills exactly the process trees it started and deletes what it created.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import psutil

RAY_CLI = os.path.join(os.path.dirname(sys.executable), "ray")


def netns_available() -> str | None:
    """Why namespace clusters cannot run here, or None."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is missing"
    probe = f"gqprobe{os.getpid()}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"ip netns add failed: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


def kill_tree(pid: int) -> None:
    """SIGKILL a process and its descendants, by their ids, and wait for them."""
    try:
        root = psutil.Process(pid)
        tree = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return
    for proc in tree:
        try:
            proc.send_signal(signal.SIGKILL)
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(tree, timeout=30)


class NamespaceCluster:
    """A Ray head (node 0) and `workers` worker nodes, one network namespace each."""

    def __init__(self, workers: int = 2, head_cpus: int = 1, worker_cpus: int = 2):
        self.workers, self.head_cpus, self.worker_cpus = workers, head_cpus, worker_cpus
        tag = os.getpid() % 100_000
        self.prefix = f"gq{tag}"  # interface names must stay under 16 characters
        self.subnet = f"10.87.{tag % 250}"
        self.token = secrets.token_hex(16)
        self.namespaces: list[str] = []
        self.nodes: list[subprocess.Popen] = []
        self.tmp = tempfile.mkdtemp(prefix="gqc-")  # short: Ray's socket paths must fit 107 characters
        self.switch = f"{self.prefix}sw"

    @property
    def address(self) -> str:
        return f"{self.host(0)}:6379"

    def host(self, node: int) -> str:
        return f"{self.subnet}.{node + 1}"

    def env(self) -> dict[str, str]:
        """The environment of every process of the cluster and of its drivers (token auth on)."""
        env = {**os.environ, "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": self.token, "PYTHONUNBUFFERED": "1",
               # a killed node is marked dead after 4 refused health checks 1 s apart, not Ray's 5 x 3 s (the
               # tests wait for it); a live raylet still has Ray's 10 s to answer each check
               "RAY_health_check_period_ms": "1000", "RAY_health_check_failure_threshold": "4",
               # no generic workers started ahead (the project's actors run in processes of their own environment),
               # as `start_local_ray` does
               "RAY_prestart_worker_first_driver": "0", "RAY_enable_worker_prestart": "0"}
        # what keeps a local Ray on loopback refuses multi-node clusters; inside a namespace Ray binds its address
        env.pop("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", None)
        return env

    def command(self, node: int, argv: list[str]) -> list[str]:
        """`argv` run inside node `node`'s namespace."""
        return ["ip", "netns", "exec", self.namespaces[node], *argv]

    def start(self) -> NamespaceCluster:
        try:
            self._network()
            for node in range(1 + self.workers):
                self._start_node(node)
            self.wait_for_nodes(1 + self.workers)
        except BaseException:
            self.stop()
            raise
        return self

    def _network(self) -> None:
        _ip("netns", "add", self.switch)
        self.namespaces.append(self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        nodes = []
        for node in range(1 + self.workers):
            ns = f"{self.prefix}n{node}"
            _ip("netns", "add", ns)
            nodes.append(ns)
            self.namespaces.append(ns)
            _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", f"p{node}", "netns", self.switch)
            _ip("-n", self.switch, "link", "set", f"p{node}", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.host(node)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
        self.namespaces = nodes + [self.switch]  # node i is namespaces[i]

    def _start_node(self, node: int, replace: bool = False) -> None:
        common = ["--block", "--disable-usage-stats", f"--node-ip-address={self.host(node)}",
                  f"--temp-dir={self.tmp}/n{node}"]
        if node == 0:
            args = ["start", "--head", "--port=6379", f"--num-cpus={self.head_cpus}", "--num-gpus=0",
                    "--include-dashboard=false", *common]
        else:
            args = ["start", f"--address={self.address}", f"--num-cpus={self.worker_cpus}", "--num-gpus=0",
                    *common]
        log = open(os.path.join(self.tmp, f"node{node}.log"), "a")
        proc = subprocess.Popen(self.command(node, [RAY_CLI, *args]), env=self.env(), stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        if replace:
            self.nodes[node] = proc
        else:
            self.nodes.append(proc)
        if node == 0:
            self._wait_for_port(0, 6379)

    def _wait_for_port(self, node: int, port: int, timeout: float = 120) -> None:
        deadline = time.monotonic() + timeout
        probe = f"import socket; socket.create_connection(('{self.host(node)}', {port}), timeout=1)"
        while time.monotonic() < deadline:
            if self.nodes[node].poll() is not None:
                raise RuntimeError(f"node {node} exited: {self.log(node)}")
            if subprocess.run(self.command(node, [sys.executable, "-c", probe]), capture_output=True).returncode == 0:
                return
            time.sleep(0.5)
        raise TimeoutError(f"node {node} did not listen on {port} within {timeout} s: {self.log(node)}")

    def run_python(self, node: int, code: str, timeout: float = 120) -> str:
        """Run Python `code` as a Ray driver inside node `node`; its stdout."""
        out = subprocess.run(self.command(node, [sys.executable, "-c", code]), env=self.env(), capture_output=True,
                             text=True, timeout=timeout)
        if out.returncode != 0:
            raise RuntimeError(f"driver in node {node} failed: {out.stderr[-3000:]}")
        return out.stdout

    def wait_for_nodes(self, count: int, timeout: float = 120) -> None:
        code = (f"import ray, time; ray.init(address='{self.address}', log_to_driver=False)\n"
                f"deadline = time.monotonic() + {timeout}\n"
                f"while sum(n['Alive'] for n in ray.nodes()) < {count} and time.monotonic() < deadline:\n"
                f"    time.sleep(0.5)\n"
                f"print(sum(n['Alive'] for n in ray.nodes()))")
        alive = int(self.run_python(0, code, timeout + 60).strip().splitlines()[-1])
        if alive < count:
            raise TimeoutError(f"{alive} of {count} Ray nodes alive after {timeout} s")

    def node_ids(self) -> dict[str, int]:
        """Ray node id -> node number (by address), for the nodes alive now."""
        code = (f"import ray, json; ray.init(address='{self.address}', log_to_driver=False)\n"
                f"print(json.dumps({{n['NodeID']: n['NodeManagerAddress'] for n in ray.nodes() if n['Alive']}}))")
        import json

        hosts = json.loads(self.run_python(0, code).strip().splitlines()[-1])
        return {node_id: int(host.rsplit(".", 1)[1]) - 1 for node_id, host in hosts.items()}

    def kill_node(self, node: int) -> None:
        """SIGKILL node `node`'s `ray start`, raylet and workers (the processes it started), by their ids."""
        kill_tree(self.nodes[node].pid)
        self.nodes[node].wait(timeout=30)

    def restart_node(self, node: int) -> None:
        """Start a killed worker node again (a fresh raylet on the same address) and wait for it to join."""
        self._start_node(node, replace=True)
        self.wait_for_nodes(1 + self.workers)

    def log(self, node: int) -> str:
        with open(os.path.join(self.tmp, f"node{node}.log")) as f:
            return f.read()[-3000:]

    def stop(self) -> None:
        for proc in reversed(self.nodes):
            kill_tree(proc.pid)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                pass
        self.nodes = []
        for ns in self.namespaces:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        self.namespaces = []
        shutil.rmtree(self.tmp, ignore_errors=True)

    def __enter__(self) -> NamespaceCluster:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
