"""docs/extending.md as a researcher follows it: a module registered from outside the package (here, from this
test) runs in a real run, and its own metric reaches metrics.jsonl and TensorBoard with no change under
services/; and the registry's tests read the registry instead of pinning its list."""

from __future__ import annotations

import dataclasses
import re

import jax.numpy as jnp
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from learner import config as learner_config
from learner import gac
from learner.algorithm import ActorCritic
from learner.td3 import make_td3
from services.common import config as cfg
from services.run.run_dir import RunDirectory
from services.run.session import execute

TINY = ["task.episode_length=10", "batch_size=8", "archive.cvt_cells=32", "learner.num_loops=3", "learner.pg_steps=3",
        "learner.minibatch_size=32", "learner.actor_critic.critic_hidden=[32, 32]", "budget.generations=6",
        "budget.evaluations=0"]


def make_probe(config: learner_config.ActorCriticConfig, obs_size: int, action_size: int) -> ActorCritic:
    """TD3 that also reports the critics' mean Q(s, a) of each update's batch: a module's own diagnostic."""
    td3 = make_td3(config, obs_size, action_size)

    def update_critic(state, batch, key):
        state, metrics = td3.update_critic(state, batch, key)
        return state, {**metrics, "q_mean": jnp.mean(td3.q_values(state, batch.obs, batch.actions))}

    return dataclasses.replace(td3, name="probe", update_critic=update_critic)


@pytest.fixture()
def registered(monkeypatch):
    """The probe in both registries, as docs/extending.md's first step puts a module there."""
    monkeypatch.setitem(learner_config.ALGORITHMS, "probe", learner_config.ALGORITHMS["td3"])
    monkeypatch.setitem(gac.MODULES, "probe", make_probe)


def test_a_modules_own_metric_reaches_the_metrics_file_and_tensorboard(registered, tmp_path):
    """The learner passed on critic_loss, actor_loss and alpha alone: a module's own diagnostics were dropped."""
    config = cfg.resolve("pga-me-td3", [*TINY, "learner.actor_critic.algorithm=probe"])
    run_dir = execute(config, str(tmp_path / "run"), quiet=True)["run_dir"]
    rows = RunDirectory(run_dir).rows()
    trained = [row for row in rows if "critic_loss" in row]  # the generations whose replay held a batch
    assert trained and all(isinstance(row.get("q_mean"), float) for row in trained)
    events = EventAccumulator(str(tmp_path / "run" / "tensorboard"))
    events.Reload()
    assert [e.value for e in events.Scalars("metrics/q_mean")] == pytest.approx([row["q_mean"] for row in trained])


def test_a_modules_metric_named_as_a_run_column_is_refused():
    from services.run.metrics import learner_columns

    assert learner_columns({"critic_loss": 1.0, "q_mean": 2.0, "train_seconds": 0.5, "critic_steps": 10}) == {
        "critic_loss": 1.0, "q_mean": 2.0, "learner_steps_per_s": 20.0}
    with pytest.raises(ValueError, match=r"\['coverage'\] are named as columns of the run's own"):
        learner_columns({"critic_loss": 1.0, "coverage": 3.0})


def test_every_registered_algorithm_is_a_choice_of_the_config():
    """The refusal names the registry's algorithms, whatever they are (it was a pinned string)."""
    with pytest.raises(cfg.ConfigError, match=re.escape(f"must be one of {list(learner_config.ALGORITHMS)}")):
        cfg.resolve("pga-me-td3", ["learner.actor_critic.algorithm=ppo"])
    assert set(gac.MODULES) == set(learner_config.ALGORITHMS)
