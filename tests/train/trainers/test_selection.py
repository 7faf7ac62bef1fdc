"""Model selection on paired validation draws (issue 28 item 5)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from swarm_env.sim.rng import HELDOUT_LAYOUT_BASE, training_layout_seeds
from train.config import load_train_config
from train.trainers import train
from train.trainers.selection import (
    Candidates,
    candidate_controller,
    choose,
    paired_difference,
    validation_layout_seeds,
)


def test_paired_difference_interval():
    a = np.array([0.5, 0.6, 0.7, 0.8])
    d = paired_difference(a + 0.1, a)
    assert d["mean"] == pytest.approx(0.1) and d["lo"] == pytest.approx(0.1) and d["hi"] == pytest.approx(0.1)
    rng = np.random.default_rng(0)
    noisy = paired_difference(a + rng.normal(0, 0.1, 4), a)
    assert noisy["lo"] < noisy["mean"] < noisy["hi"]


def test_ties_prefer_the_later_policy_and_a_clear_win_the_earlier():
    rng = np.random.default_rng(1)
    base = rng.uniform(0.3, 0.9, 32)
    # an early candidate equal to the final up to noise: the final is kept
    tie = {100: base + rng.normal(0, 0.02, 32), 200: base}
    pick, reason, _ = choose(tie)
    assert pick == 200 and "ties prefer the later" in reason
    # an early candidate better by a clear margin on every layout: it is chosen
    win = {100: base + 0.05 + rng.normal(0, 0.01, 32), 200: base, 300: base + rng.normal(0, 0.01, 32)}
    pick, reason, diffs = choose(win)
    assert pick == 100 and diffs[100]["lo"] > 0 and "beats the final" in reason
    # two better ones: the higher validation mean
    two = {100: base + 0.05, 150: base + 0.08, 200: base}
    assert choose(two)[0] == 150


def test_validation_layouts_are_from_the_training_distribution_but_disjoint():
    v = validation_layout_seeds(32, train_seed=0)
    assert len(set(v)) == 32 and max(v) < HELDOUT_LAYOUT_BASE
    for seed in (0, 1, 5, 99):
        assert not set(validation_layout_seeds(32, seed)) & set(training_layout_seeds(256, offset=seed))


def test_candidate_controller_names_the_missing_candidate(tmp_path):
    Candidates(tmp_path).save(160, {"policy.pt": lambda p: p.write_bytes(b"")})
    cfg = load_train_config(TINY)
    with pytest.raises(FileNotFoundError, match=r"no candidate 320 .* \[160\]"):
        candidate_controller(tmp_path, cfg, 320)


TINY = {
    "name": "tiny_select",
    "scenario": "small_20v5",
    "scenario_overrides": {"t_final": 5.0, "attacker_distance": 10.0},
    "algo_kwargs": {"n_steps": 8, "batch_size": 80, "n_epochs": 2},
    "policy": {"residual": "greedy"},
    "env": {"mode": "P0"},
    "normalize": {"obs": False},
    "n_envs": 4,
    "total_timesteps": 320,
    "eval": {"freq": 160, "episodes": 4},
    "checkpoint": {"freq": 160},
    "select": {"layouts": 6, "runs": 4},
}


@pytest.mark.slow
def test_sb3_run_selects_on_validation_and_says_why(tmp_path):
    out = tmp_path / "run"
    res = train(load_train_config(TINY), out, progress=False)
    sel = json.loads((out / "selection.json").read_text())
    assert [c["step"] for c in sel["candidates"]] == [0, 160, 320]  # the residual's base at 0, then each eval
    assert sel["final_step"] == 320 and sel["selected_step"] in (0, 160, 320)
    assert res["selected_step"] == sel["selected_step"] and sel["reason"]
    assert len(sel["validation"]["layouts"]) == 6
    best = json.loads((out / "best.json").read_text())
    assert best["timesteps"] == sel["selected_step"] and "validation" in best["selected_by"]
    chosen = torch.load(Candidates(out).path(sel["selected_step"]), weights_only=True)
    loaded = torch.load(out / "best_policy.pt", weights_only=True)
    assert all(torch.equal(chosen["state_dict"][k], loaded["state_dict"][k]) for k in chosen["state_dict"])
    for c in sel["candidates"]:
        assert c["minus_final"]["lo"] <= c["minus_final"]["mean"] <= c["minus_final"]["hi"]
    from agents.policy import PolicyController

    ctrl = candidate_controller(out, load_train_config(TINY), sel["selected_step"])
    assert isinstance(ctrl, PolicyController)
    sd = ctrl.model.state_dict()
    assert all(torch.equal(sd[k], loaded["state_dict"][k]) for k in loaded["state_dict"])


APG = dict(name="apg_tiny_select", scenario="small_20v5", scenario_overrides=dict(t_final=8.0, attacker_distance=12.0),
           algo="apg", apg=dict(iterations=4, layouts=2, layout_pool=4, lr=3e-3, window=40),
           policy=dict(net_arch=[16]), eval=dict(freq=2, episodes=8, mode="P0"), checkpoint=dict(freq=2, keep=2),
           select=dict(layouts=4, runs=4), torch_threads=1)


@pytest.mark.slow
def test_feedback_run_selects_on_validation(tmp_path):
    from agents.feedback import APGController

    out = tmp_path / "run"
    res = train(load_train_config(APG), out, progress=False)
    sel = json.loads((out / "selection.json").read_text())
    assert [c["step"] for c in sel["candidates"]] == [2, 4]
    assert res["selected_step"] == sel["selected_step"]
    chosen = torch.load(Candidates(out).path(sel["selected_step"]), weights_only=True)["state_dict"]
    loaded = torch.load(out / "best_policy.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(chosen[k], loaded[k]) for k in chosen)
    APGController.load(out)  # the folder loads the chosen policy
    ctrl = candidate_controller(out, load_train_config(APG), sel["selected_step"])
    assert isinstance(ctrl, APGController)
    assert all(torch.equal(v, loaded[k]) for k, v in ctrl.policy.state_dict().items())


ANCHOR = {**TINY, "name": "tiny_anchor", "select": None, "policy": {"net_arch": [32]},
          "anchor": {"controller": "greedy", "coef": 5.0, "decay_timesteps": 480, "epochs": 3, "batch_size": 64},
          "total_timesteps": 480, "eval": {"freq": 160, "episodes": 4}}


@pytest.mark.slow
def test_anchor_pulls_the_policy_to_its_teacher_and_decays(tmp_path):
    """anchor: a decaying BC penalty to a teacher (here greedy): the actor's distance to the teacher
    falls across the updates, and the run logs the timestep-0 evaluation of the initial policy."""
    from stable_baselines3.common.callbacks import CallbackList

    from train.trainers.sb3 import AnchorPenalty, TeacherLabels, _find, _make_env, build_model

    cfg = load_train_config(ANCHOR)
    venv = _make_env(cfg)
    model = build_model(cfg, venv, None)
    pen = AnchorPenalty(cfg, _find(venv, TeacherLabels))
    mses = []

    orig = pen._on_rollout_start

    def spy():
        orig()
        mses.append(pen.logger.name_to_value.get("anchor/mse"))

    pen._on_rollout_start = spy
    model.learn(480, callback=CallbackList([pen]))
    mses = [m for m in mses if m is not None]  # the first rollout has no update before it
    assert len(mses) >= 2 and mses[-1] < mses[0]
    assert pen.coef() == 0.0  # decayed to 0 at decay_timesteps
    out = tmp_path / "run"
    train(cfg, out, progress=False)
    hist = json.loads((out / "eval_history.json").read_text())
    assert hist[0]["timesteps"] == 0  # the initial (anchored) policy is evaluated before any update
