"""Run configuration: presets, dotted overrides with typed values and precise errors, TOML round trip."""

from __future__ import annotations

import glob
import os
import tomllib

import pytest

from learner.config import ALGORITHMS
from services.common import config as cfg
from services.run.compare import compare
from services.run.offspring import batch_split
from services.run.processes import placement

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
COMMITTED_RUNS = sorted(glob.glob(os.path.join(REPO, "benchmarks", "results", "runs", "**", "config.toml"),
                              recursive=True))


def test_presets_are_the_papers_algorithms_with_its_defaults():
    # the paper's presets are there (a new module's may be added beside them: the list is read, not pinned)
    assert {"map-elites", "pga-me-droq-reg", "pga-me-droq-reg-cutd", "pga-me-original", "pga-me-sac", "pga-me-td3",
            "td3", "sac", "droq"} <= set(cfg.preset_names())
    assert {cfg.load_preset(n).learner.actor_critic.algorithm for n in cfg.preset_names()} <= set(ALGORITHMS)
    td3 = cfg.load_preset("pga-me-td3")
    assert (td3.batch_size, td3.variation.iso_sigma, td3.variation.line_sigma, td3.variation.p_pg) == (128, 0.01, 0.1,
                                                                                                       0.5)
    ac = td3.learner.actor_critic
    assert (ac.critic_hidden, ac.policy_hidden, ac.critic_lr, ac.actor_lr, ac.discount, ac.tau) == (
        (256, 256), (64, 64), 3e-4, 3e-4, 0.99, 0.005)
    assert (td3.learner.pg_steps, td3.learner.pg_lr, td3.learner.replay_capacity, td3.learner.minibatch_size) == (
        100, 1e-3, 10**6, 256)
    me = cfg.load_preset("map-elites")
    assert me.variation.p_pg == 0 and not me.needs_learner
    single = [n for n in ALGORITHMS if n in cfg.preset_names()]  # a module's baseline preset is named as it
    assert {n: cfg.load_preset(n).mode for n in single} == dict.fromkeys(single, "single-policy")
    assert cfg.load_preset("pga-me-sac").evaluation.stochastic  # SAC policies sample, as in the paper
    assert cfg.load_preset("pga-me-sac").policy_spec.head == "gaussian" and td3.policy_spec.head == "deterministic"


def test_pga_me_presets_train_at_the_papers_budget():
    """(algorithm, G, G_critic, G_actor) and the critic steps per generation (G x G_critic) of each preset:
    the paper's main comparison at G = 5,000, and the original PGA-ME's 300 critic steps."""
    expected = {"pga-me-td3": ("td3", 5000, 2, 1, 10_000), "pga-me-sac": ("sac", 5000, 1, 1, 5_000),
                "pga-me-droq-reg": ("droq", 5000, 1, 1, 5_000), "pga-me-droq-reg-cutd": ("droq", 5000, 20, 1, 100_000),
                "pga-me-original": ("td3", 150, 2, 1, 300), "pga-me-crossq": ("crossq", 5000, 2, 1, 10_000)}
    for name, want in expected.items():
        learner = cfg.load_preset(name).learner
        assert (learner.actor_critic.algorithm, learner.num_loops, learner.critic_steps, learner.actor_steps,
                learner.num_loops * learner.critic_steps) == want, name


def test_single_policy_presets_state_their_update_ratio_per_transition():
    """TD3, SAC and CrossQ: one critic update per transition; DroQ: 20 (and one actor update per transition)."""
    ratios = {}
    for name in ("td3", "sac", "droq", "crossq"):
        sp = cfg.load_preset(name).single_policy
        loops = sp.loops_per_env_step(128)  # updates after each step of the preset's 128 environments
        ratios[name] = (sp.critic_updates_per_transition, loops * sp.policy_delay / 128, loops / 128)
    assert ratios == {"td3": (1.0, 1.0, 0.5), "sac": (1.0, 1.0, 1.0), "droq": (20.0, 20.0, 1.0),
                      "crossq": (1.0, 1.0, 0.5)}
    with pytest.raises(cfg.ConfigError, match=r"20 x 3 = 60 critic updates per env step, which must be a whole, "
                                              r"non-zero multiple of policy_delay \(7\)"):
        cfg.resolve("droq", ["batch_size=3", "single_policy.policy_delay=7"])


@pytest.mark.parametrize("path", COMMITTED_RUNS, ids=[os.path.basename(os.path.dirname(p)) for p in COMMITTED_RUNS])
def test_committed_run_configs_load(path):
    config = cfg.load_toml(path)  # what `gacqd resume` reads
    assert config.task.name in path


def test_compare_reads_the_committed_runs(tmp_path):
    result = compare([os.path.dirname(p) for p in COMMITTED_RUNS], str(tmp_path))
    groups = {row["preset"] for row in result["summary"]}
    assert {g.split(" (")[0] for g in groups} == {cfg.load_toml(p).preset for p in COMMITTED_RUNS}
    # the pga-me-td3 runs of two configs (before the fidelity changes, and an older one) stay apart
    assert len([g for g in groups if g.startswith("pga-me-td3 (")]) == 2


def test_overrides_as_written_in_the_issue():
    config = cfg.resolve("pga-me-td3", ["task.episode_length=10", "batch_size=8"])
    assert (config.task.episode_length, config.batch_size) == (10, 8)
    config = cfg.resolve("pga-me-sac", ["learner.actor_critic.critic_hidden=[512, 512]", "variation.p_pg=1",
                                        "budget.time_limit=21h", "task.name=humanoid_uni",
                                        "evaluation.stochastic=false"])
    assert config.learner.actor_critic.critic_hidden == (512, 512) and config.variation.p_pg == 1.0
    assert config.budget.seconds == 21 * 3600 and config.task.name == "humanoid_uni"
    assert not config.evaluation.stochastic


@pytest.mark.parametrize("item,message", [
    ("batch_size=eight", "batch_size must be an integer, got 'eight'"),
    ("batch_size=0", "batch_size must be >= 1"),
    ("learner.critic_stepz=3", "unknown key 'learner.critic_stepz': LearnerConfig has no field 'critic_stepz'"),
    ("task=ant_uni", "'task' is a section"),
    ("task.name.x=1", "task.name is not a section"),
    ("learner.actor_critic.algorithm=ppo", f"must be one of {list(ALGORITHMS)}, got 'ppo'"),
    ("variation.p_pg=1.5", "p_pg must be in [0, 1], got 1.5"),
    ("evaluation.stochastic=1", "must be true or false, got 1"),
    ("learner.actor_critic.critic_hidden=256", "must be a list like [256, 256]"),
    ("budget.time_limit=3 days", "time_limit must look like"),
    ("batch_size", "--set expects key=value"),
])
def test_bad_overrides_name_the_key(item, message):
    with pytest.raises(cfg.ConfigError) as error:
        cfg.resolve("pga-me-td3", [item])
    assert message in str(error.value)


def test_unknown_preset_lists_the_presets():
    with pytest.raises(cfg.ConfigError, match="unknown preset 'pga-me'; presets: crossq, droq, map-elites"):
        cfg.load_preset("pga-me")


@pytest.mark.parametrize("name", cfg.preset_names())
def test_toml_round_trip(name):
    config = cfg.resolve(name, ['description=with "quotes" and \\ backslash', "budget.time_limit=1h30m"])
    assert cfg.from_dict(cfg.RunConfig, tomllib.loads(cfg.to_toml(config))) == config


def _other_value(key: str, value) -> tuple[str, object]:
    """A valid value of `key` other than `value`: the literal `--set` takes, and the value it means."""
    special = {"mode": "single-policy", "task.name": "hopper_uni", "archive.grid": "10x10",
               "budget.time_limit": "90m", "learner.actor_critic.algorithm": "sac", "pipeline": "sync",
               "evaluation.placement": "pack", "task.start": "random",
               "learner.actor_critic.policy_activation": "tanh"}
    if key in special:
        return f'"{special[key]}"', special[key]
    if isinstance(value, bool):
        return ("false" if value else "true"), not value
    if isinstance(value, int):
        return str(value + 2), value + 2
    if isinstance(value, float):
        return repr(value / 2 if value else 0.25), value / 2 if value else 0.25
    if isinstance(value, tuple):
        other = tuple(v + 1 for v in value) + (7,)
        return str(list(other)), other
    return f'"not {value}"', f"not {value}"


def test_every_key_can_be_set_to_another_value_alone():
    """Each key set to a value other than its default takes that value, and no other key changes."""
    config = cfg.RunConfig()
    before = dict(cfg.keys(config))
    for key, value in before.items():
        literal, expected = _other_value(key, value)
        after = dict(cfg.keys(cfg.override(config, key, literal)))
        assert after[key] == expected != value, key
        assert {k for k in before if after[k] != before[k]} == {key}, key


def test_pipeline_values_are_checked_by_name():
    with pytest.raises(cfg.ConfigError, match=r"pipeline must be one of \['auto', 'device', 'sync'\]"):
        cfg.override(cfg.RunConfig(), "pipeline", '"tick"')
    with pytest.raises(cfg.ConfigError, match="pipeline must be 'sync' or 'auto' for single-policy runs"):
        cfg.resolve("td3", ["pipeline=device"])
    with pytest.raises(cfg.ConfigError, match=r"placement must be one of \['spread', 'pack'\]"):
        cfg.override(cfg.RunConfig(), "evaluation.placement", "strict_spread")
    with pytest.raises(cfg.ConfigError, match="num_workers must be >= 1"):
        cfg.override(cfg.RunConfig(), "evaluation.num_workers", "0")


def test_string_keys_take_a_bare_value():
    """`--set archive.grid=10` is the grid "10", not the integer 10 (a string field takes its text)."""
    config = cfg.resolve("pga-me-td3", ["archive.grid=10", "description=5", "task.name=hopper_uni"])
    assert (config.archive.grid, config.description, config.task.name) == ("10", "5", "hopper_uni")
    assert cfg.resolve("pga-me-td3", ['archive.grid="16x16"']).archive.grid == "16x16"


def test_durations():
    assert cfg.parse_duration("1h30m") == 5400 and cfg.parse_duration("45s") == 45
    assert cfg.parse_duration("0.5h") == 1800
    assert cfg.parse_duration("") == float("inf")
    with pytest.raises(ValueError):
        cfg.parse_duration("5 minutes")


def test_loops_batch_keeps_the_learners_loops_per_evaluation_at_another_batch():
    """G = 150 per 128 evaluations at B = 4096 is 4,800 loops a generation (in every place a generation's loops
    are counted); without `loops_batch`, G loops a generation whatever B."""
    from services.run.progress import generation_cost

    scaled = cfg.resolve("pga-me-original", ["batch_size=4096", "learner.loops_batch=128"])
    assert scaled.learner.num_loops == 150 and scaled.learner.for_batch(4096).num_loops == 4800
    assert scaled.learner.for_batch(4096).for_batch(4096).num_loops == 4800  # applied once
    assert "train() of G = 4,800 loops: 9,600 critic" in generation_cost(scaled)
    fixed = cfg.resolve("pga-me-original", ["batch_size=4096"])
    assert fixed.learner.for_batch(4096).num_loops == 150 and "G = 150 loops" in generation_cost(fixed)
    with pytest.raises(cfg.ConfigError, match="loops_batch must be >= 0"):
        cfg.override(cfg.RunConfig(), "learner.loops_batch", "-1")


def test_batch_split_and_placement():
    assert batch_split(cfg.load_preset("pga-me-td3")) == (64, 63, 1)  # QDax's PGA-ME split: ga, pg, actor
    assert batch_split(cfg.load_preset("map-elites")) == (128, 0, 0)
    assert batch_split(cfg.resolve("pga-me-td3", ["variation.p_pg=1"])) == (0, 127, 1)
    assert placement(0, 4) == (0.0, 0.0)
    assert placement(1, 2) == (0.5, 0.25)  # one GPU shared: half the learner's, half the workers'
    assert placement(4, 3) == (1.0, 1.0)  # learner on GPU 0, a whole GPU per worker on the rest
    assert placement(2, 2) == (1.0, 0.5)
    assert placement(8, 3) == (1.0, 2.0)


def test_progress_leaves_the_first_generation_of_a_session_out_of_the_pace():
    import io

    from services.run.progress import Progress

    stream = io.StringIO()
    progress = Progress(cfg.resolve("pga-me-td3", ["budget.generations=50", "budget.evaluations=0"]), stream=stream)
    row = {"evaluations": 128, "time": 0.0, "qd_score": 1.0, "coverage": 1.0, "max_fitness": 1.0,
           "env_steps_per_s": 1.0, "offspring_pg": 64}
    progress({**row, "generation": 0, "time_generation": 134.0})  # compiling: no pace yet
    progress({**row, "generation": 1, "time_generation": 2.0})
    progress({**row, "generation": 2, "time_generation": 4.0})
    lines = stream.getvalue().splitlines()
    assert [line.rsplit("ETA ", 1)[1] for line in lines] == ["-", "1m36s", "2m21s"]  # 48 x 2 s, 47 x 3 s


def test_the_eta_is_taken_from_the_generations_with_pg_variation():
    """The GA-only generations before the replay holds a batch skip the learner's work: the ETA is the pace of
    those after them (it was the GA-only pace: `ETA 59s` where six minutes remained)."""
    import io

    from services.run.progress import Progress

    stream = io.StringIO()
    progress = Progress(cfg.resolve("pga-me-td3", ["budget.generations=50", "budget.evaluations=0"]), stream=stream)
    row = {"evaluations": 128, "time": 0.0, "qd_score": 1.0, "coverage": 1.0, "max_fitness": 1.0,
           "env_steps_per_s": 1.0}
    progress({**row, "generation": 0, "time_generation": 30.0, "offspring_init": 128})  # random genotypes
    for g in (1, 2, 3):
        progress({**row, "generation": g, "time_generation": 0.5, "offspring_ga": 128})  # the replay fills
    progress({**row, "generation": 4, "time_generation": 8.0, "offspring_ga": 64, "offspring_pg": 63,
              "offspring_actor": 1})
    etas = [line.rsplit("ETA ", 1)[1] for line in stream.getvalue().splitlines()]
    assert etas == ["-", "-", "-", "-", "6m00s"]  # 45 generations x 8 s
    ga_only = Progress(cfg.resolve("map-elites", ["budget.generations=50", "budget.evaluations=0"]), io.StringIO())
    assert not ga_only._ga_only({**row, "offspring_ga": 128})  # no learner: GA is its whole cost


def test_the_description_names_the_overrides_of_the_presets_settings():
    """config.toml's description said "G = 5,000" after `--set learner.num_loops=150`."""
    preset = cfg.resolve("pga-me-td3").description
    changed = cfg.resolve("pga-me-td3", ["learner.num_loops=150", "budget.generations=3", "seed=2"]).description
    assert changed == f"{preset} (here with learner.num_loops=150)"
    assert cfg.resolve("pga-me-td3", ["budget.generations=3"]).description == preset
    assert cfg.resolve("pga-me-td3", ["description=mine", "batch_size=8"]).description == "mine"


def test_the_generation_cost_says_which_generations_are_ga_only():
    from services.run.progress import generation_cost

    cost = generation_cost(cfg.resolve("pga-me-td3", ["batch_size=8", "task.episode_length=10"]))  # 80 a generation
    assert "Generation 0 is random and generations 1-3 are GA-only" in cost  # 256 transitions: 4 generations
    assert "replay to hold a training batch (256 transitions)" in cost
    assert generation_cost(cfg.resolve("pga-me-td3")).endswith("Generation 0 is random")  # 128 x 1000 steps
    small = cfg.resolve("pga-me-td3", ["batch_size=8", "task.episode_length=10"])
    resumed = generation_cost(small, first=2)  # a resume at generation 2 (its replay back with the checkpoint)
    assert "random" not in resumed and "Generations 2-3 are GA-only" in resumed  # numbered as metrics.csv does
    assert generation_cost(small, first=4).endswith("x 100 steps")  # nothing random or GA-only left


def test_eta_is_the_first_budget_limit_at_the_recent_pace():
    from services.run.budget import eta_seconds

    row = {"generation": 9, "evaluations": 1280, "time": 60.0}
    by_generations = cfg.resolve("pga-me-td3", ["budget.generations=50", "budget.evaluations=0"])
    assert eta_seconds(by_generations, row, 2.0) == 40 * 2.0
    by_evaluations = cfg.resolve("pga-me-td3", ["budget.evaluations=2000"])  # 720 left: 6 batches of 128
    assert eta_seconds(by_evaluations, row, 2.0) == 6 * 2.0
    by_time = cfg.resolve("pga-me-td3", ["budget.evaluations=0", "budget.time_limit=90s"])
    assert eta_seconds(by_time, row, 2.0) == 30.0
    assert eta_seconds(cfg.resolve("pga-me-td3", ["budget.evaluations=0"]), row, 2.0) is None


def test_the_start_key_is_jax_randoms_without_jax():
    """A run's start key, computed without JAX (`gacqd archive serve` records it), is jax.random's."""
    import jax
    import numpy as np

    from services.common import random_keys

    for seed in (0, 1, 42, -1, -7, 2**31 - 1, 2**31, 2**32 + 5, 2**40 + 3):
        expected = np.asarray(jax.random.fold_in(jax.random.PRNGKey(seed), cfg.START_STREAM), np.uint32)
        assert random_keys.fold_in(random_keys.seed_key(seed), cfg.START_STREAM) == tuple(expected.tolist()), seed
        assert cfg.resolve("map-elites", [f"seed={seed}"]).start_key == tuple(expected.tolist())
    assert cfg.resolve("map-elites", ["task.start=random"]).start_key is None
