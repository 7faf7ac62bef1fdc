"""The centralised Gymnasium env: checkers, registration, episode rules, bad input."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import swarm_env  # noqa: F401  (registers the id)
from swarm_env.envs.gym_env import HVUDefenseGymEnv
from swarm_env.envs.hvu_defense_v0 import parallel_env

ID = "swarm_env/HVUDefense-v0"
FIGHT = dict(t_final=10.0, lambda_a=1.0, lambda_d=1.0, attacker_distance=14.0)


def test_gymnasium_check_env_on_made_env():
    env = gym.make(ID, t_final=5.0, mode="P0")
    assert isinstance(env.unwrapped, HVUDefenseGymEnv)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the checker's "render without render_mode" notice
        gym_check_env(env.unwrapped)
        gym_check_env(gym.make(ID, t_final=5.0, render_mode="rgb_array").unwrapped)


def test_sb3_check_env():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sb3_check_env(gym.make(ID, t_final=5.0).unwrapped, warn=True)


def test_spaces_and_kwargs():
    env = gym.make(ID, scenario="small_20v5", mode="P3", t_final=2.0, k_attackers=3)
    assert env.action_space.shape == (15,)
    assert env.observation_space.shape == (2 + 8 * 25,)
    assert env.unwrapped.scenario.mode == "P3"
    with pytest.raises(TypeError, match="not_a_field"):
        gym.make(ID, not_a_field=3)


@pytest.mark.parametrize("mode", ["P0", "P2"])
def test_equals_parallel_env_state(mode):
    g = HVUDefenseGymEnv(mode=mode, **FIGHT)
    p = parallel_env(mode=mode, **FIGHT)
    obs, _ = g.reset(seed=3)
    p.reset(seed=3)
    np.testing.assert_array_equal(obs, p.state())
    rng = np.random.default_rng(0)
    total = 0.0
    while p.agents:
        a = rng.uniform(-1, 1, 15).astype(np.float32)
        obs, r, term, trunc, info = g.step(a)
        _, rp, _, _, _ = p.step({k: a[3 * int(k.split("_")[1]) : 3 * int(k.split("_")[1]) + 3] for k in p.agents})
        np.testing.assert_array_equal(obs, p.state())
        assert r == next(iter(rp.values()))
        assert isinstance(r, float) and isinstance(term, bool) and isinstance(trunc, bool)
        total += r
        assert g.observation_space.contains(obs)
        if term or trunc:
            break
    assert not p.agents or mode == "P0"
    assert total == pytest.approx(-(1 - info["hvu_q"]), abs=1e-6)
    with pytest.raises(RuntimeError, match="ended"):
        g.step(np.zeros(15))


def test_truncation_at_t_final():
    g = gym.make(ID, mode="P2", t_final=3.0)
    g.reset(seed=0)
    n, trunc = 0, False
    while not trunc:
        _, _, term, trunc, _ = g.step(np.zeros(15, np.float32))
        assert not term
        n += 1
    assert n == 6


def test_bad_input():
    g = HVUDefenseGymEnv(t_final=3.0)
    with pytest.raises(RuntimeError, match="reset"):
        g.step(np.zeros(15))
    g.reset(seed=0)
    before = g.simulator.state.defender_pos.clone()
    bad = np.zeros(15)
    bad[7] = math.nan
    with pytest.raises(ValueError, match="defender_2"):
        g.step(bad)
    with pytest.raises(ValueError, match="shape"):
        g.step(np.zeros(14))
    assert torch.equal(before, g.simulator.state.defender_pos)
    o1 = g.step(np.full(15, 50.0))[0]
    g2 = HVUDefenseGymEnv(t_final=3.0)
    g2.reset(seed=0)
    np.testing.assert_array_equal(o1, g2.step(np.ones(15))[0])  # clipped


def test_render_rgb_array():
    g = gym.make(ID, t_final=1.0, render_mode="rgb_array")
    g.reset(seed=0)
    f = g.render()
    assert f.shape[2] == 3 and f.dtype == np.uint8


def test_the_id_is_found_without_importing_swarm_env_first():
    """Gymnasium 1.x has no plugin entry points; its ``module:id`` form imports the module: a client that
    only calls ``gymnasium.make(env_id)`` (CleanRL's ``--env-id``) needs no ``import swarm_env``."""
    import json
    import os
    import subprocess
    import sys

    code = ("import sys, json, gymnasium as gym\n"
            "assert 'swarm_env' not in sys.modules\n"
            "env = gym.make('swarm_env:swarm_env/HVUDefense-v0', t_final=1.0)\n"
            "obs, _ = env.reset(seed=0)\n"
            "print(json.dumps([type(env.unwrapped).__name__, list(obs.shape)]))\n")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False,
                         env={**os.environ, "SWARM_NO_COMPILE": "1"})
    assert run.returncode == 0, run.stderr[-2000:]
    name, shape = json.loads(run.stdout.splitlines()[-1])
    assert name == "HVUDefenseGymEnv" and shape == list(HVUDefenseGymEnv(t_final=1.0).observation_space.shape)
