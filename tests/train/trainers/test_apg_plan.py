"""Residual on a plan for SB3 training: fixed layouts in the VecEnv, the plan tracker as base."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.bernstein import BernsteinTrajectory
from agents.optimizer import heuristic_guesses
from swarm_env import initial_layout, load_scenario
from swarm_env.envs.vec_env import make_vec_env
from train.config import load_train_config
from train.trainers.sb3 import ResidualVecEnv

SHORT = dict(t_final=4.0, attacker_distance=16.0)


def test_fixed_layouts_start_every_engagement_and_cycle_attacker_layouts() -> None:
    sc = load_scenario("small_20v5", **SHORT)
    env = make_vec_env(n_envs=3, seed=7, scenario="small_20v5", mode="P2", layout_seed=5,
                       attacker_layouts=[11, 12], **SHORT)
    env.reset()
    att = {s: initial_layout(sc, s)[0] for s in (11, 12)}
    dfd = initial_layout(sc, 5)[1]
    st = env.simulator.state
    assert torch.equal(st.defender_pos, dfd.expand(3, -1, -1))
    assert [next(s for s in att if torch.equal(att[s], st.attacker_pos[b])) for b in range(3)] == [11, 12, 11]
    for _ in range(sc.n_steps // 10):  # to t_f: every engagement auto-resets with its next layout
        env.step(np.zeros((env.num_envs, 3), np.float32))
    st = env.simulator.state
    assert [next(s for s in att if torch.equal(att[s], st.attacker_pos[b])) for b in range(3)] == [12, 11, 12]
    assert torch.equal(st.defender_pos, dfd.expand(3, -1, -1)) and int(st.step.max()) == 0
    env.seed(7)  # a seeded reset repeats the sequence
    env.reset()
    assert torch.equal(env.simulator.state.attacker_pos[0], att[11])
    with pytest.raises(ValueError, match="needs a layout_seed"):
        make_vec_env(n_envs=1, attacker_layouts=[1], **SHORT)


def test_residual_on_a_plan_trains_from_the_plans_layout(tmp_path) -> None:
    sc = load_scenario("small_20v5", **SHORT)
    _, dfd = initial_layout(sc, 0, dtype=torch.float64)
    plan = BernsteinTrajectory(torch.as_tensor(dict(heuristic_guesses(sc, dfd.numpy(), 8))["shell r=3 arrive=4"]),
                               sc.t_final)
    plan.save(tmp_path / "trajectory.npz")
    spec = f"plan:{tmp_path}"
    with pytest.raises(ValueError, match=r"start .* away from the plan"):  # without the layout option
        ResidualVecEnv(make_vec_env(n_envs=2, seed=0, mode="P2", **SHORT), spec).reset()
    env = ResidualVecEnv(make_vec_env(n_envs=2, seed=0, mode="P2", layout_seed=0, **SHORT), spec)
    env.reset()
    base = env.base_actions()
    assert np.abs(base).max() > 0  # the plan moves the defenders
    env.step(np.zeros((env.num_envs, 3), np.float32))
    # the config puts training and evaluation on the same layout
    cfg = load_train_config("ppo_plan_small")
    assert cfg.env.layout_seed == 0 and cfg.eval.layout_seed == 0 and cfg.policy.residual.startswith("plan:")
