"""QD-score, coverage and max fitness of groups of runs at equal evaluations, as a Markdown table.

    python -m benchmarks.equal_evaluations benchmarks/results/runs/fidelity_ant_uni/*/

Runs are grouped as `gacqd compare` groups them (preset, task, T, and the config keys a preset's runs
differ in). Every run is read at the largest evaluation count that all runs of its task reached (the
last row at or below it), so runs stopped early by a deadline are compared where they all were; each
cell is the median over seeds with the seeds' values in brackets.
"""

from __future__ import annotations

import argparse

import numpy as np

from services.run import metrics as M
from services.run.compare import group_runs, label, load_run

METRICS = M.CURVES


def at_evaluations(run, evaluations: float) -> dict:
    """The metrics of the run's last row at or below `evaluations`."""
    i = int(np.searchsorted(run.column("evaluations"), evaluations, side="right")) - 1
    return {m: float(run.column(m)[i]) for m in METRICS}


def table(run_dirs: list[str]) -> str:
    groups = group_runs(load_run(d) for d in run_dirs)
    lines = []
    for setting in dict.fromkeys(s for _, s in groups):
        members = {name: runs for (name, s), runs in groups.items() if s == setting}
        common = min(run.final("evaluations") for runs in members.values() for run in runs)
        lines += [f"{label(setting)} at {common:,.0f} evaluations", "",
                  "| group | seeds | QD-score | coverage (%) | max fitness |", "| --- | --- | --- | --- | --- |"]
        for name, runs in members.items():
            values = [at_evaluations(run, common) for run in runs]
            cells = [f"{np.median([v[m] for v in values]):,.1f} [{', '.join(f'{v[m]:,.1f}' for v in values)}]"
                     for m in METRICS]
            lines.append(f"| {name} | {', '.join(str(r.seed) for r in runs)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+")
    print(table(parser.parse_args().run_dirs))


if __name__ == "__main__":
    main()
