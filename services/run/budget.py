"""A run's budget in numbers: which limit is reached, how many generations it allows, the time left at a
pace. Light (no JAX, no Ray): the checks before a run and the progress line use it."""

from __future__ import annotations

import math

from services.common.config import RunConfig
from services.run import metrics as M


def budget_reached(config: RunConfig, generations: int, evaluations: int, elapsed: float) -> str | None:
    """Which budget limit `generations`, `evaluations` and `elapsed` seconds reach (as the run would say it)."""
    b = config.budget
    if b.generations and generations >= b.generations:
        return f"the generation budget ({b.generations:,})"
    if b.evaluations and evaluations >= b.evaluations:
        return f"the evaluation budget ({b.evaluations:,})"
    if elapsed >= b.seconds:
        return f"the time limit ({b.time_limit})"
    return None


def generations_planned(config: RunConfig) -> int | None:
    """The generations the budget allows (None with a time limit only)."""
    b = config.budget
    counts = ([b.generations] if b.generations else []) + ([math.ceil(b.evaluations / config.batch_size)]
                                                             if b.evaluations else [])
    return min(counts) if counts else None


def eta_seconds(config: RunConfig, row: dict, seconds_per_generation: float) -> float | None:
    """Seconds until the first budget limit at `seconds_per_generation` (the recent pace)."""
    b = config.budget
    left = []
    if b.generations:
        left.append((b.generations - row[M.GENERATION] - 1) * seconds_per_generation)
    if b.evaluations:
        left.append(-(-(b.evaluations - row[M.EVALUATIONS]) // config.batch_size) * seconds_per_generation)
    if math.isfinite(b.seconds):
        left.append(b.seconds - row[M.TIME])
    return max(0.0, min(left)) if left else None
