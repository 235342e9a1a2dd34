"""How fast the commands start, as a user meets them: `gacqd archive serve` to its `listening` line, a run's
refusals (an archive of another episode length, a wrong token, an unreachable address), a warm tiny run
(T = 10, B = 8, 3 generations) to each of its lines, and a resume of a finished one for 2 more generations.

    python -m benchmarks.startup --out benchmarks/results/startup_cpu.json

Each figure is wall-clock seconds from the process's start (`subprocess.Popen`) to the line, on this
machine as it is (other processes count): serve's is the median of `--starts` new archives of one cached
tessellation (the first start, which computes it, is left out), the refusals' the median of 3 each, the run's
each of `--runs` warm starts after a first that fills the compilation caches (their median and maximum), the
resume's each of `--runs` resumes (`--generations 5`) of a finished warm run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

from benchmarks.common import card_name, versions, write_records

TINY = ["--set", "task.episode_length=10", "--set", "batch_size=8", "--set", "archive.cvt_cells=32", "--set",
        "learner.num_loops=3", "--set", "learner.pg_steps=3", "--set", "learner.minibatch_size=32", "--set",
        "learner.actor_critic.critic_hidden=[32,32]", "--generations", "3", "--quiet"]


def gacqd(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


def timed_lines(command: list[str], env: dict, until: str | None = None) -> tuple[list[tuple[float, str]], int]:
    """(seconds since the start, line) of every line the command prints (stdout and stderr together), and its
    exit code; stopped (SIGTERM) after the first line starting with `until`."""
    start = time.monotonic()
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    lines = []
    for line in proc.stdout:
        lines.append((round(time.monotonic() - start, 3), line.rstrip("\n")))
        if until and line.startswith(until):
            proc.terminate()
            break
    proc.communicate(timeout=120)
    return lines, proc.returncode


def serve_starts(env: dict, folder: str, starts: int) -> dict:
    seconds = []
    for i in range(starts + 1):  # the first computes the CVT (its centroids then cached)
        lines, _ = timed_lines(gacqd("archive", "serve", "--dir", os.path.join(folder, f"a{i}"), "--port", "0"), env,
                               until="listening")
        seconds.append(next(t for t, line in lines if line.startswith("listening")))
    recovered, _ = timed_lines(gacqd("archive", "serve", "--dir", os.path.join(folder, "a0"), "--port", "0"), env,
                               until="listening")
    return {"first_s": seconds[0], "new_s": seconds[1:], "new_median_s": statistics.median(seconds[1:]),
            "existing_s": next(t for t, line in recovered if line.startswith("listening"))}


def refusals(env: dict, folder: str) -> dict:
    served = subprocess.Popen(gacqd("archive", "serve", "--dir", os.path.join(folder, "t10"), "--port", "0", "--token",
                                    "secret", "--set", "task.episode_length=10"), stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True, env=env)
    try:
        address = served.stdout.readline().split()[1]
        cases = {"episode_length": ["--archive", address, "--token", "secret", "--set", "task.episode_length=20"],
                 "token": ["--archive", address, "--token", "wrong", "--set", "task.episode_length=10"],
                 "unreachable": ["--archive", "127.0.0.1:1"]}
        out = {}
        for name, args in cases.items():
            times, last = [], None
            for _ in range(3):
                start = time.monotonic()
                result = subprocess.run(gacqd("run", *args, "--run-dir", os.path.join(folder, "refused")),
                                        capture_output=True, text=True, env=env, timeout=120)
                times.append(round(time.monotonic() - start, 3))
                last = result
            out[name] = {"seconds": times, "median_s": statistics.median(times), "exit_code": last.returncode,
                         "stderr": last.stderr.strip()}
        return out
    finally:
        served.terminate()
        served.communicate(timeout=60)


def tiny_run(env: dict, folder: str, runs: int) -> dict:
    """The first start fills the compilation caches; the `runs` after it are warm: each one's first generation
    line and exit, and the lines of the last."""
    timed_lines(gacqd("run", *TINY, "--run-dir", os.path.join(folder, "run-cold")), env)
    first_generation, exits = [], []
    for i in range(runs):
        lines, code = timed_lines(gacqd("run", *TINY, "--run-dir", os.path.join(folder, f"run-warm{i}")), env)
        if code != 0:
            raise RuntimeError(f"the tiny run exited with {code}: {lines[-5:]}")
        first_generation.append(next(t for t, line in lines if line.startswith("gen ")))
        exits.append(lines[-1][0])
    resumed_first, resumed_exits = [], []
    for i in range(runs):
        resumed, code = timed_lines(gacqd("resume", os.path.join(folder, f"run-warm{i}"), "--generations", "5",
                                          "--quiet"), env)
        if code != 0:
            raise RuntimeError(f"the resume exited with {code}: {resumed[-5:]}")
        resumed_first.append(next(t for t, line in resumed if line.startswith("gen ")))
        resumed_exits.append(resumed[-1][0])
    return {"first_generation_line_s": first_generation, "first_generation_median_s":
            statistics.median(first_generation), "first_generation_max_s": max(first_generation), "exit_s": exits,
            "exit_code": code, "resume_first_generation_line_s": resumed_first,
            "resume_first_generation_median_s": statistics.median(resumed_first),
            "resume_first_generation_max_s": max(resumed_first), "resume_exit_s": resumed_exits,
            "lines": [[t, line[:140]] for t, line in lines], "resume_lines": [[t, line[:140]] for t, line in resumed]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--starts", type=int, default=5, help="new archives of serve's median")
    parser.add_argument("--runs", type=int, default=7, help="warm tiny runs, and resumes of them")
    parser.add_argument("--only-runs", action="store_true", help="the tiny runs and resumes only")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="gacqd-startup-") as folder:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "GACQD_JAX_CACHE": os.environ.get("GACQD_JAX_CACHE", "")
               or os.path.join(os.path.expanduser("~"), ".cache", "gacqd", "jax")}
        record = {"benchmark": "startup", "card": card_name(), "versions": versions(),
                  **({} if args.only_runs else {"serve": serve_starts(env, folder, args.starts),
                                                "refusals": refusals(env, folder)}),
                  "tiny_run": tiny_run(env, folder, args.runs)}
    print(json.dumps({k: v for k, v in record.items() if k != "tiny_run"} | {
        "tiny_run": {k: v for k, v in record["tiny_run"].items() if not k.endswith("lines")}}, indent=2))
    write_records(args.out, [record])


if __name__ == "__main__":
    main()
