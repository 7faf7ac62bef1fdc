"""`swarm train` with algo: dagger: the recorder's labels, distillation, kill -9 and resume, the schema."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from agents import resolve_controller
from agents.feedback import APGController, load_apg_policy
from swarm_env import Simulator, initial_layout, load_scenario
from swarm_env.sim.rng import is_heldout_layout
from train.config import ConfigError, TrainConfig, load_train_config
from train.trainers import train
from train.trainers.dagger import DaggerRecorder, _Dagger, collection_seed

from .._resume import assert_kill9_resume_equals_uninterrupted

ROOT = Path(__file__).resolve().parents[3]
OVR = dict(t_final=6.0, attacker_distance=12.0, lambda_a=0.5, lambda_d=1.0)
TINY = dict(name="dagger_tiny", scenario="small_20v5", scenario_overrides=OVR, algo="dagger",
            dagger=dict(teacher="greedy", rounds=3, runs=8, layouts=2, layout_pool=4, epochs=30, batch_size=256,
                        lr=3e-3),
            policy=dict(net_arch=[32]), eval=dict(freq=2, episodes=8, mode="P0"), checkpoint=dict(freq=1, keep=2),
            torch_threads=1)


def _state(path: Path) -> dict:
    return torch.load(path, weights_only=True)["state_dict"]


def test_recorder_labels_the_teacher_relative_to_the_base() -> None:
    """Teacher = the student's own base: every label is exactly zero; no base: the label is the teacher's
    mean action over the decision (in units of u_max), one sample per living defender and decision."""
    sc = load_scenario("small_20v5", mode="P0", **OVR)
    cfg = TrainConfig(**{**TINY, "policy": {"net_arch": [8], "residual": "greedy"}})
    for residual, zero in (("greedy", True), (None, False)):
        cfg = TrainConfig(**{**TINY, "policy": {"net_arch": [8], "residual": residual}})
        rec = DaggerRecorder(resolve_controller("greedy", sc), APGController.from_config(cfg), teacher_acts=True)
        sim = Simulator(sc, batch_size=4, seed=3)
        rec.reset(sim)
        with torch.no_grad():
            sim.rollout(rec)
        x, y = rec.samples()
        decisions = torch.stack(rec.masks).sum()
        assert len(x) == len(y) == int(decisions) > 0
        assert x.shape[1] == rec.student.policy.obs_dim and y.shape[1] == 3
        if zero:
            assert torch.equal(y, torch.zeros_like(y))
        else:
            assert float(y.abs().max()) <= 1.0 + 1e-6 and float(y.abs().mean()) > 0.1


def test_dagger_run_distils_the_teacher_and_is_a_controller(tmp_path) -> None:
    cfg = TrainConfig(**TINY)
    run = tmp_path / "run"
    res = train(cfg, run, progress=False)
    for f in ("config.yaml", "policy.pt", "best_policy.pt", "eval_history.json", "results.json",
              "checkpoints/checkpoint.json"):
        assert (run / f).exists(), f
    hist = json.loads((run / "eval_history.json").read_text())
    assert [h["timesteps"] for h in hist] == [2, 3] and hist[-1]["final"]
    assert res["algo"] == "dagger" and res["iterations"] == 3
    # the student imitates greedy pursuit on states it has never seen (the nominal layout, other P0 draws)
    sc = load_scenario("small_20v5", mode="P0", **OVR)
    att0, dfd0 = initial_layout(sc, 0)
    student = APGController.from_config(cfg, load_apg_policy(run / "policy.pt", cfg))
    untrained = APGController.from_config(cfg)
    greedy = resolve_controller("greedy", sc)

    def gap(ctrl) -> float:
        sim = Simulator(sc, batch_size=4, seed=99)
        sim.reset(attacker_pos=att0, defender_pos=dfd0)
        rec = DaggerRecorder(greedy, ctrl, teacher_acts=True)
        rec.reset(sim)
        with torch.no_grad():
            sim.rollout(rec)
        x, y = rec.samples()
        with torch.no_grad():
            return float((ctrl.policy(x) - y).square().mean())

    assert gap(student) < 0.5 * gap(untrained)
    ctrl = resolve_controller(str(run))
    assert isinstance(ctrl, APGController) and ctrl.name == "dagger"
    # rounds draw layouts from the training pool, the nominal one first, and P0 draws far from eval seeds
    d = _Dagger(cfg, load_scenario("small_20v5", **OVR))
    assert all(d.seeds(r)[0] == 0 and not any(is_heldout_layout(s) for s in d.seeds(r)) for r in range(3))
    assert d.seeds(0)[1:] != d.seeds(1)[1:]
    att = d._attackers(1)
    assert att.shape[0] == 8 and torch.equal(att[0], initial_layout(sc, 0)[0]) and torch.equal(att[3], att[0])
    assert collection_seed(0, 0) not in (0, 1, 12345) and collection_seed(0, 1) != collection_seed(0, 0)


def test_dagger_resume_after_kill_9_equals_an_uninterrupted_run(tmp_path) -> None:
    assert_kill9_resume_equals_uninterrupted(tmp_path, {**TINY, "dagger": {**TINY["dagger"], "rounds": 4}})


def test_dagger_config_schema(tmp_path) -> None:
    cfg = load_train_config(ROOT / "configs" / "train" / "dagger_mpc_small.yaml")
    assert cfg.algo == "dagger" and cfg.dagger.teacher.startswith("mpc:") and cfg.policy.residual.startswith("plan:")
    with pytest.raises(ConfigError, match="needs a dagger: section"):
        load_train_config({k: v for k, v in TINY.items() if k != "dagger"})
    with pytest.raises(ConfigError, match="dagger: is the section of algo dagger"):
        load_train_config({**TINY, "algo": "ppo"})
    with pytest.raises(ConfigError, match=r"multiple of dagger\.layouts"):
        load_train_config({**TINY, "dagger": {**TINY["dagger"], "runs": 9}})
    with pytest.raises(ConfigError, match=r"unknown key 'dagger\.round'"):
        load_train_config({**TINY, "dagger": {**TINY["dagger"], "round": 3}})
    with pytest.raises(ValueError, match="no_such_controller"):  # a bad teacher fails before any round
        train(TrainConfig(**{**TINY, "dagger": {**TINY["dagger"], "teacher": "no_such_controller"}}),
              tmp_path / "bad", progress=False)
