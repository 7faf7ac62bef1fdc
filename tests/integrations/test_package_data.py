"""Named configs: found in the package (a wheel), in the checkout (editable), or in a user's folder."""

from __future__ import annotations

from pathlib import Path

import pytest

import swarm_env
from swarm_env import ScenarioError, load_scenario
from swarm_env.sim.scenario import config_root, scenario_dir
from train.config import ConfigError, load_train_config

ROOT = Path(__file__).resolve().parents[2]


def test_checkout_configs_found_by_name():
    """In a clone (editable install) the repository's configs/ is the one copy."""
    assert config_root() == ROOT / "configs"
    assert swarm_env.available_scenarios() == sorted(p.stem for p in (ROOT / "configs" / "scenarios").glob("*.yaml"))
    assert load_train_config("ppo_shared_small").name == "ppo_shared_small"


def test_shipped_copy_preferred(tmp_path, monkeypatch):
    """A wheel ships configs/ as swarm_env/configs; importlib.resources finds it first."""
    import importlib.resources

    pkg = tmp_path / "swarm_env"
    (pkg / "configs" / "scenarios").mkdir(parents=True)
    (pkg / "configs" / "scenarios" / "shipped_only.yaml").write_text("n_attackers: 3\n")
    monkeypatch.setattr(importlib.resources, "files", lambda name: pkg if name == "swarm_env" else None)
    assert config_root() == pkg / "configs"
    assert swarm_env.available_scenarios() == ["shipped_only"]
    assert load_scenario("shipped_only").n_attackers == 3


def test_users_own_folders(tmp_path, monkeypatch):
    (tmp_path / "mine.yaml").write_text("n_attackers: 7\nn_defenders: 2\n")
    monkeypatch.setenv("SWARM_SCENARIO_DIR", str(tmp_path))
    assert scenario_dir() == tmp_path and swarm_env.available_scenarios() == ["mine"]
    assert load_scenario("mine").n_attackers == 7
    with pytest.raises(ScenarioError, match=r"unknown scenario 'small_20v5'.*\['mine'\]"):
        load_scenario("small_20v5")
    monkeypatch.setenv("SWARM_CONFIG_DIR", str(tmp_path))
    with pytest.raises(ConfigError, match="ppo_shared_small"):
        load_train_config("ppo_shared_small")


def test_every_config_is_shipped():
    """setup.py ships ``*.yaml`` in each folder of configs/: nothing else may hide there."""
    others = [p for p in (ROOT / "configs").rglob("*") if p.is_file() and p.suffix != ".yaml"]
    assert not others, f"not shipped in the wheel (setup.py ships *.yaml only): {others}"
