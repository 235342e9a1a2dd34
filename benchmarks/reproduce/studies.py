"""The reproduction studies of docs/REPRODUCTION.md, and a runner that takes them to completion over several
sessions of limited device time.

    python benchmarks/reproduce/studies.py STUDY --root DIR [--deadline SECONDS] [--export DIR] [--set KEY=VALUE]

Each run of STUDY is `gacqd run` into DIR/RUN; a run directory already there is continued with `gacqd resume`
(runs checkpoint every generation), one whose metrics reached its budget is skipped, and so is one whose
metrics are already in --export (a finished run brought back from an earlier machine). With --deadline the
runner stops the run in progress with SIGTERM (it checkpoints) when the time is up and starts no run it
cannot finish. Finished runs' config, metrics and plots are copied to --export/STUDY/RUN (what is
committed); once every run of the study is there, `gacqd compare` writes its tables and figures to
--export/compare/STUDY (beside the run directories, so `gacqd compare --export/STUDY/*` works too).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shutil
import signal
import subprocess
import sys
import time

from services.run import metrics as M
from services.run.run_dir import RunDirectory

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
TASKS = ("ant_uni", "halfcheetah_uni", "humanoid_uni")
SEEDS = (0, 1, 2)
EVALUATIONS = int(os.environ.get("EVALUATIONS", 5_000))  # per run: the reduced budget (the paper's: 10^6)
G_SWEEP = (150, 500, 2_500, 5_000, 25_000)
# DroQ Reg. + C-UTD was capped in time in the paper (21 h for 10^6 evaluations); the same cap per evaluation, here
# also for the single-policy baselines, whose DroQ (20 critic updates per transition) would take 6 h at 10^4.
CUTD_SECONDS_PER_EVALUATION = 21 * 3600 / 1_000_000
# TD3 at CrossQ's optimiser settings (lr 1e-3, Adam b1 0.5, no target actor): the control that isolates CrossQ's
# critic (batch renormalization, the joint pass, no target critic) from the rest of its recipe (docs/crossq.md)
CROSSQ_OPTIMISER = ("learner.actor_critic.critic_lr=0.001", "learner.actor_critic.actor_lr=0.001",
                    "learner.actor_critic.td3.adam_b1=0.5", "learner.actor_critic.td3.target_actor=false")


@dataclasses.dataclass(frozen=True)
class Run:
    preset: str
    task: str
    seed: int
    settings: tuple[str, ...] = ()
    seconds: float | None = None  # a wall-clock cap besides the evaluation budget

    @property
    def name(self) -> str:
        extra = "".join("_" + key.split(".")[-1] + value for key, _, value in (s.partition("=") for s in self.settings))
        return f"{self.preset}_{self.task}{extra}_s{self.seed}"


def studies(evaluations: int = EVALUATIONS) -> dict[str, list[Run]]:
    cap = CUTD_SECONDS_PER_EVALUATION * evaluations
    return {
        # 1. the Deep RL baselines, reward only: as many environment steps as a PGA-ME run's evaluations x T
        "baselines": [Run(p, t, s, seconds=cap) for p in ("td3", "sac", "droq") for t in TASKS for s in SEEDS],
        # 2. PGA-ME with each actor-critic at the paper's main budget (10^4 critic steps per generation)
        "main": [Run(p, t, s, seconds=cap if p == "pga-me-droq-reg-cutd" else None)
                 for p in ("pga-me-td3", "pga-me-sac", "pga-me-droq-reg", "pga-me-droq-reg-cutd")
                 for t in TASKS for s in SEEDS],
        # 3. G: TD3 on halfcheetah, SAC on humanoid (with TD3 on humanoid at G = 5,000 beside it)
        "g_sweep": [Run(p, t, s, (f"learner.num_loops={g}",)) for p, t in (("pga-me-td3", "halfcheetah_uni"),
                                                                         ("pga-me-sac", "humanoid_uni"))
                    for g in G_SWEEP for s in SEEDS]
                   + [Run("pga-me-td3", "humanoid_uni", s, ("learner.num_loops=5000",)) for s in SEEDS],
        # 4. beyond the paper: PGA-ME (CrossQ) beside PGA-ME (TD3) at the original PGA-ME's training budget (300
        # critic steps a generation: G = 150 x G_critic 2 for both), on ant_uni (docs/crossq.md)
        "crossq": [Run(p, "ant_uni", s, ("learner.num_loops=150",)) for p in ("pga-me-td3", "pga-me-crossq")
                   for s in SEEDS] + [Run("pga-me-td3", "ant_uni", s, ("learner.num_loops=150", *CROSSQ_OPTIMISER))
                                      for s in SEEDS],
        # 5. and their single-policy baselines, one critic update per transition
        "crossq_baselines": [Run(p, "ant_uni", s) for p in ("td3", "crossq") for s in SEEDS]
                            + [Run("td3", "ant_uni", s, CROSSQ_OPTIMISER) for s in SEEDS],
    }


def last_row(run_dir: str) -> dict | None:
    """The last metrics row of a run directory (None if it has none)."""
    rows = RunDirectory(run_dir).rows()
    return rows[-1] if rows else None


def evaluations_done(run_dir: str) -> int:
    row = last_row(run_dir)
    return row[M.EVALUATIONS] if row else 0


def finished(run_dir: str, run: Run, evaluations: int) -> bool:
    """Its evaluation budget reached, or its time cap (the run stopped within a generation of it)."""
    row = last_row(run_dir)
    if row is None:
        return False
    return row[M.EVALUATIONS] >= evaluations or (run.seconds is not None
                                                 and row[M.TIME] >= run.seconds - row[M.TIME_GENERATION])


def command(run: Run, run_dir: str, evaluations: int, extra: list[str]) -> list[str]:
    gacqd = [sys.executable, "-m", "services.cli"]
    if RunDirectory(run_dir).is_run:
        return [*gacqd, "resume", run_dir, "--quiet"]
    limits = ["--evaluations", str(evaluations)] + (["--time-limit", f"{int(run.seconds)}s"] if run.seconds else [])
    settings = [a for s in (*run.settings, *extra) for a in ("--set", s)]
    return [*gacqd, "run", "--preset", run.preset, "--task", run.task, "--seed", str(run.seed), *limits,
            "--run-dir", run_dir, "--quiet", *settings]


def export(run_dir: str, out: str) -> None:
    """The run's config, metrics and plots (no checkpoints, no archive) to `out`."""
    run, copy = RunDirectory(run_dir), RunDirectory(out)
    os.makedirs(out, exist_ok=True)
    for name in ("config_file", "run_json", "metrics_jsonl", "metrics_csv"):
        shutil.copy2(getattr(run, name), getattr(copy, name))
    shutil.copytree(run.plots, copy.plots, dirs_exist_ok=True)


def run_study(study: str, root: str, deadline: float | None, export_dir: str | None, extra: list[str],
              evaluations: int = EVALUATIONS, seconds_per_run: float = 0.0, only: str | None = None) -> dict[str, str]:
    """Run, continue or skip every run of `study` (those whose name matches the regex `only`); returns
    {run name: done | stopped | not started}."""
    start, status = time.monotonic(), {}
    runs = [r for r in studies(evaluations)[study] if only is None or re.search(only, r.name)]
    for run in runs:
        run_dir = os.path.join(root, study, run.name)
        exported = export_dir and os.path.join(export_dir, study, run.name)
        if (exported and finished(exported, run, evaluations)) or finished(run_dir, run, evaluations):
            status[run.name] = "done"
            continue
        left = None if deadline is None else deadline - (time.monotonic() - start)
        if left is not None and left < max(seconds_per_run, 60):
            status[run.name] = "not started"
            continue
        os.makedirs(os.path.dirname(run_dir), exist_ok=True)
        print(f"{run.name}: {'resuming' if os.path.exists(run_dir) else 'starting'}", flush=True)
        with open(run_dir + ".log", "a") as log:
            proc = subprocess.Popen(command(run, run_dir, evaluations, extra), cwd=REPO, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True)
            try:
                proc.wait(timeout=left)
            except subprocess.TimeoutExpired:
                proc.send_signal(signal.SIGTERM)  # the run checkpoints and stops; `gacqd resume` continues it
                proc.wait(timeout=120)
        status[run.name] = "done" if finished(run_dir, run, evaluations) else "stopped"
        if status[run.name] == "done" and exported:
            export(run_dir, exported)
        print(f"{run.name}: {status[run.name]} at {evaluations_done(run_dir)} evaluations", flush=True)
    if export_dir and all(s == "done" for s in status.values()):
        dirs = [os.path.join(export_dir, study, r.name) for r in runs]
        subprocess.run([sys.executable, "-m", "services.cli", "compare", *dirs, "--out",
                        os.path.join(export_dir, "compare", study)], cwd=REPO, check=True)
    return status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("study", choices=list(studies()))
    parser.add_argument("--root", required=True, help="where the run directories are (continued if there)")
    parser.add_argument("--deadline", type=float, default=None, help="seconds this call may take")
    parser.add_argument("--seconds-per-run", type=float, default=0.0,
                        help="start no run with less time left (an unfinished run is lost with a fresh machine)")
    parser.add_argument("--export", default=None, help="directory of the finished runs' metrics and the comparison")
    parser.add_argument("--evaluations", type=int, default=EVALUATIONS, help="budget per run")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="for every run")
    parser.add_argument("--only", default=None, metavar="REGEX", help="the runs whose name matches (e.g. _s0$)")
    args = parser.parse_args(argv)
    status = run_study(args.study, args.root, args.deadline, args.export, args.set, args.evaluations,
                       args.seconds_per_run, args.only)
    counts = {s: list(status.values()).count(s) for s in ("done", "stopped", "not started")}
    print(f"{args.study}: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
