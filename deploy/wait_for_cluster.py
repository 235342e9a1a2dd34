"""Wait until a Ray cluster declares at least the given CPUs and GPUs; then run COMMAND, if given.

    python deploy/wait_for_cluster.py --gpus 8 --timeout 1800 -- gacqd run ... --address auto

`gacqd run` reads `ray.cluster_resources()` once, at start, to place the learner and the evaluator
workers (services.run.processes.placement). On a cluster whose worker nodes are still joining (`ray up`
returns once the head is up; KubeRay can submit a job before every worker Pod has joined) it would
see too few GPUs and size the placement for those. Run through this instead.

Exits 1 on timeout; with COMMAND, replaces itself with it (so its exit status is COMMAND's, and so
is its process: signals reach it directly). One program instead of `A && B`, so it needs no shell
quoting inside a RayJob entrypoint, which KubeRay's submitter passes through a shell of its own.

--expand-env expands $NAME and ${NAME} in COMMAND's words from this process's environment. A RayJob
entrypoint goes through two shells (the submitter Pod's, then the job supervisor's on the head), so
a secret such as `--token '$GACQD_ARCHIVE_TOKEN'` (single-quoted) reaches this script unexpanded and
is filled in here from the head's environment: it never appears in the RayJob spec, the submitter's
command line or the Ray job's recorded entrypoint (only in the argv of the command run here).

Only the standard library and Ray; no gacqd import.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time


def wait(address: str, gpus: float, cpus: float, timeout: float, interval: float) -> bool:
    import ray

    ray.init(address=address, logging_level="warning", log_to_driver=False)
    deadline = time.monotonic() + timeout
    try:
        while True:
            resources = ray.cluster_resources()
            have_gpus, have_cpus = resources.get("GPU", 0.0), resources.get("CPU", 0.0)
            nodes = sum(1 for n in ray.nodes() if n.get("Alive"))
            state = f"{nodes} nodes, {have_cpus:g}/{cpus:g} CPUs, {have_gpus:g}/{gpus:g} GPUs"
            if have_gpus >= gpus and have_cpus >= cpus:
                print(f"wait_for_cluster: ready: {state}", file=sys.stderr, flush=True)
                return True
            if time.monotonic() >= deadline:
                print(f"wait_for_cluster: timed out after {timeout:g} s: {state}", file=sys.stderr, flush=True)
                return False
            print(f"wait_for_cluster: waiting: {state}", file=sys.stderr, flush=True)
            time.sleep(interval)
    finally:
        ray.shutdown()


def expand(word: str) -> str:
    """$NAME and ${NAME} from the environment; an unset NAME is an error, not an empty string."""
    def value(match: re.Match) -> str:
        name = match.group(1) or match.group(2)
        if name not in os.environ:
            raise SystemExit(f"wait_for_cluster: --expand-env: ${name} is not set")
        return os.environ[name]

    return re.sub(r"\$(?:\{([A-Za-z_][A-Za-z0-9_]*)\}|([A-Za-z_][A-Za-z0-9_]*))", value, word)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    command: list[str] = []
    if "--" in argv:
        at = argv.index("--")
        argv, command = argv[:at], argv[at + 1:]
    parser = argparse.ArgumentParser(usage="%(prog)s [--gpus N] [--cpus N] [--timeout S] [-- COMMAND ...]",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--address", default="auto", help="Ray address (default: auto, this node's cluster)")
    parser.add_argument("--gpus", type=float, default=0.0, help="GPUs the cluster must declare")
    parser.add_argument("--cpus", type=float, default=0.0, help="CPUs the cluster must declare")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds to wait (default 1800)")
    parser.add_argument("--interval", type=float, default=5.0, help="seconds between checks (default 5)")
    parser.add_argument("--expand-env", action="store_true",
                        help="expand $NAME / ${NAME} in COMMAND from this environment (unset names: an error)")
    args = parser.parse_args(argv)
    if args.expand_env:
        command = [expand(word) for word in command]
    if not wait(args.address, args.gpus, args.cpus, args.timeout, args.interval):
        return 1
    if command:
        sys.stdout.flush()
        os.execvp(command[0], command)
    return 0


if __name__ == "__main__":
    sys.exit(main())
