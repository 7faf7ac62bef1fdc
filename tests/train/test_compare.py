"""``swarm compare`` on a tiny budget: every controller kind, paired evaluation, table and figure."""

from __future__ import annotations

import json

import pytest
import yaml

from train.cli import main
from train.compare import load_compare_config
from train.config import ConfigError

from .trainers.test_sb3 import TINY


def _config(tmp_path):
    train_cfg = tmp_path / "tiny_train.yaml"
    train_cfg.write_text(yaml.safe_dump(TINY))
    return {
        "name": "tiny_compare",
        "scenario": "small_20v5",
        "scenario_overrides": {"t_final": 5.0, "attacker_distance": 10.0},
        "runs": 8,
        "controllers": [
            {"label": "stationary", "spec": "stationary"},
            {"label": "greedy pursuit", "spec": "greedy"},
            {"label": "screen", "spec": "screen"},
            {"label": "Bernstein (P2)", "optimize": {"mode": "P2", "iters": 2, "stationary_iters": 1, "order": 6}},
            {"label": "PPO shared", "train": {"config": str(train_cfg)}},
        ],
    }


def test_compare_builds_evaluates_and_reuses(tmp_path, capsys):
    cfg = tmp_path / "cmp.yaml"
    cfg.write_text(yaml.safe_dump(_config(tmp_path)))
    out = tmp_path / "out"
    assert main(["compare", "--config", str(cfg), "--out", str(out)]) == 0
    res = json.loads((out / "comparison.json").read_text())
    labels = [r["label"] for r in res["rows"]]
    assert labels == ["stationary", "greedy pursuit", "screen", "Bernstein (P2)", "PPO shared"]
    for r in res["rows"]:
        h = r["hvu_survival"]
        assert 0 <= h["lo"] <= h["mean"] <= h["hi"] <= 1
        assert (r["runs"], r["seed"], r["layout_seed"]) == (8, 0, 0)  # paired
    assert (out / "comparison.png").stat().st_size > 10_000
    md = (out / "comparison.md").read_text()
    assert "| PPO shared |" in md and "HVU survival" in md
    assert (out / "artifacts" / "bernstein_p2" / "trajectory.npz").exists()
    assert (out / "artifacts" / "ppo_shared" / "model.zip").exists()
    # a rerun reuses the artefacts and gives the same table (same seeds, deterministic controllers)
    capsys.readouterr()
    assert main(["compare", "--config", str(cfg), "--out", str(out)]) == 0
    assert "reusing" in capsys.readouterr().out
    again = json.loads((out / "comparison.json").read_text())
    assert [r["hvu_survival"] for r in again["rows"]] == [r["hvu_survival"] for r in res["rows"]]
    # a reused training keeps its recorded training time as the build cost (not the reuse's milliseconds)
    trained = json.loads((out / "artifacts" / "ppo_shared" / "results.json").read_text())["wall_s_this_session"]
    assert again["rows"][-1]["build_s"] == pytest.approx(trained) and trained > 0.05


def test_compare_config_errors_name_the_entry(tmp_path):
    data = _config(tmp_path)
    data["controllers"].append({"label": "broken", "spec": "greedy", "train": {"config": "x"}})
    with pytest.raises(ConfigError, match="broken"):
        load_compare_config(data)
    data = _config(tmp_path)
    data["controllers"][0]["lable"] = "typo"
    with pytest.raises(ConfigError, match="lable"):
        load_compare_config(data)
    data = _config(tmp_path)
    data["controllers"].append({"label": "stationary", "spec": "stationary"})
    with pytest.raises(ConfigError, match="unique"):
        load_compare_config(data)


def test_shipped_compare_configs_validate():
    for name in ("compare_small", "compare_100v25"):
        cfg = load_compare_config(name)
        kinds = {("spec" if c.spec else "optimize" if c.optimize else "train") for c in cfg.controllers}
        assert kinds == {"spec", "optimize", "train"}
