"""Training-config schema: defaults, shipped configs, overrides and errors that name the field."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from train.config import ConfigError, TrainConfig, apply_overrides, load_train_config

CONFIGS = sorted((Path(__file__).resolve().parents[2] / "configs" / "train").glob("*.yaml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_configs_validate(path):
    cfg = load_train_config(path)
    assert cfg.name == path.stem
    assert cfg.total_timesteps > 0


def test_shipped_config_set_covers_the_issue():
    names = {p.stem for p in CONFIGS}
    assert {"ppo_shared_small", "ppo_shared_100v25", "ppo_central_small", "sac_shared_small"} <= names


def test_yaml_number_strings_are_numbers(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("total_timesteps: 1e4\nalgo_kwargs: {learning_rate: 3e-4}\neval: {freq: 5e3}\n")
    raw = yaml.safe_load(p.read_text())
    assert isinstance(raw["total_timesteps"], str)  # PyYAML's reading
    cfg = load_train_config(p)
    assert cfg.total_timesteps == 10_000 and cfg.algo_kwargs["learning_rate"] == 3e-4 and cfg.eval.freq == 5000


def test_set_overrides_nested_keys():
    cfg = load_train_config("ppo_shared_small", ["algo_kwargs.learning_rate=1e-4", "env.mode=P0", "n_envs=8",
                                                 "scenario_overrides.t_final=10"])
    assert (cfg.algo_kwargs["learning_rate"], cfg.env.mode, cfg.n_envs) == (1e-4, "P0", 8)
    assert cfg.env_kwargs()["t_final"] == 10
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        apply_overrides({}, ["n_envs"])


@pytest.mark.parametrize(("data", "needle"), [
    ({"n_envz": 3}, "unknown key 'n_envz'"),
    ({"env": {"moda": "P0"}}, "unknown key 'env.moda'"),
    ({"algo": "dqn"}, "algo"),
    ({"n_envs": "many"}, "n_envs"),
    ({"total_timesteps": 0}, "total_timesteps"),
    ({"env": {"mode": "P9"}}, "env.mode"),
    ({"algo_kwargs": {"learning_rat": 0.1}}, "learning_rat"),
    ({"algo_kwargs": {"seed": 3}}, "set by the trainer"),
    ({"scenario_overrides": {"lamda_a": 0.1}}, "lamda_a"),
    ({"scenario": "no_such_scenario"}, "no_such_scenario"),
    ({"policy": {"net_arch": [64, -1]}}, "policy.net_arch"),
])
def test_bad_values_name_the_field(data, needle):
    with pytest.raises(ConfigError, match=needle):
        load_train_config(data)


@settings(max_examples=25, deadline=None)
@given(key=st.sampled_from(["n_envs", "total_timesteps", "seed", "eval.episodes", "checkpoint.keep"]),
       value=st.one_of(st.text(alphabet="xyz", min_size=1, max_size=4), st.floats(-5, -0.5), st.booleans()))
def test_bad_numbers_are_rejected_with_their_key(key, value):
    top = key.split(".")[-1]
    with pytest.raises(ConfigError, match=top):
        load_train_config(apply_overrides({}, [f"{key}={yaml.safe_dump(value).splitlines()[0]}"]))


def test_missing_config_lists_known_ones():
    with pytest.raises(ConfigError, match="ppo_shared_small"):
        load_train_config("nope")


def test_defaults_are_a_valid_config():
    assert TrainConfig().algo == "ppo"
