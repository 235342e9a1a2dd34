"""An archive for a run's config, created or opened in one place: `gacqd archive serve` and a run's embedded
archive open theirs here, and a run checks a served archive's `info` here (`mismatch`). Imports no JAX or
MuJoCo: sizes come from the task table (`evaluators.task_specs`), the genotype's from the policy's
definition (`learner.config.genotype_size`), the start key from `services.common.random_keys`."""

from __future__ import annotations

import dataclasses

from archive_store.store import ArchiveStore
from archive_store.tessellation import Tessellation, parse_tessellation
from evaluators.task_specs import TASKS, SolverSettings
from learner.config import PolicySpec, genotype_size
from services.common.config import RunConfig


def create_store(directory: str, task: str, tessellation: Tessellation, episode_length: int = 1000,
                 policy: dict | None = None, stochastic: bool = False,
                 start_key: tuple[int, int] | None = None) -> ArchiveStore:
    """A new store for `task`: genotype size from the task's policy network, QD offset from its rewards.

    Its info records what a client needs to run an elite again as it was evaluated: the task, episode
    length, policy definition, whether actions were sampled (`stochastic`), the key of the one start state
    of every evaluation (`start_key`; None where each started from its own key's) and the physics settings.
    """
    spec = PolicySpec.from_dict(policy) if policy else PolicySpec()
    if stochastic and spec.head != "gaussian":
        raise ValueError(f"stochastic evaluation samples Gaussian-head actions; this policy's head is {spec.head!r}")
    t = TASKS[task]
    if tessellation.descriptor_size != t.descriptor_size:
        raise ValueError(f"task {task} has {t.descriptor_size} descriptor dimensions, the tessellation "
                         f"{tessellation.descriptor_size}")
    info = {"task": task, "episode_length": episode_length, "policy": spec.to_dict(), "obs_size": t.obs_size,
            "action_size": t.action_size, "reward_offset": t.reward_offset, "stochastic": bool(stochastic),
            "start_key": None if start_key is None else [int(k) for k in start_key],
            "solver": dataclasses.asdict(SolverSettings())}
    return ArchiveStore.create(directory, tessellation, genotype_size(spec, t.obs_size, t.action_size),
                               qd_offset=t.reward_offset * episode_length, info=info)


def open_store(config: RunConfig, directory: str, check: bool = True) -> ArchiveStore:
    """The durable archive for `config` in `directory`: recovered if it holds one (which must suit the
    config, unless not `check`: a ValueError), else created with the config's tessellation, task, episode
    length, policy definition, action sampling and start key."""
    if ArchiveStore.exists(directory):
        store = ArchiveStore(directory)
        problem = mismatch(store.info, config) if check else None
        if problem:
            store.close()
            raise ValueError(f"the archive in {directory} {problem}")
        return store
    a = config.archive
    dims = TASKS[config.task.name].descriptor_size
    tessellation = parse_tessellation(a.grid or None, None if a.grid else a.cvt_cells, dims, seed=a.cvt_seed)
    return create_store(directory, config.task.name, tessellation, config.task.episode_length,
                        config.policy_spec.to_dict(), config.stochastic_evaluation, config.start_key)


def mismatch(info: dict, config: RunConfig) -> str | None:
    """What makes an archive (its info) unfit for a run of `config`, or None. Archives made before their
    info recorded `stochastic` are taken as they are on that point; those made before it recorded
    `start_key` hold evaluations from random starts."""
    key = config.start_key
    expected = {"task": config.task.name, "episode_length": config.task.episode_length,
                "policy": config.policy_spec.to_dict(), "stochastic": config.stochastic_evaluation,
                "start_key": None if key is None else list(key)}
    for name, value in expected.items():
        if info.get(name, value if name == "stochastic" else None) != value:
            return f"holds {name}={info.get(name)!r}, this run needs {value!r}"
    return None
