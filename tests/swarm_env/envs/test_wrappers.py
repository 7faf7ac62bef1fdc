"""KeepDeadDefenders: a fixed set of agents per episode over P0 deaths, PettingZoo's API test."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from swarm_env import parallel_env
from swarm_env.envs.wrappers import KeepDeadDefenders

LETHAL = dict(mode="P0", t_final=10.0, lambda_a=3.0, lambda_d=1.0, attacker_distance=14.0)


def test_dead_defenders_stay_until_the_end_with_zero_observation_and_reward() -> None:
    env = KeepDeadDefenders(parallel_env(**LETHAL))
    obs, _ = env.reset(seed=0)
    everyone = list(env.possible_agents)
    assert env.agents == everyone
    rng = np.random.default_rng(0)
    seen_dead, steps = False, 0
    while env.agents:
        dead = [a for a in everyone if a not in env.unwrapped.agents]
        obs, rew, term, trunc, _ = env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents})
        steps += 1
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(everyone)
        for a in dead:
            seen_dead = True
            assert not obs[a].any() and rew[a] == 0.0
        if env.agents:
            assert not any(term.values()) and not any(trunc.values())
        else:  # the end: every agent is told, each exactly once
            assert all(term[a] or trunc[a] for a in everyone)
            assert all(term[a] and not trunc[a] for a in dead)
    assert seen_dead, "no defender died: the test did not test death masking"
    assert env.step({}) == ({}, {}, {}, {}, {})
    with pytest.raises(ValueError, match="not in this episode"):
        env.reset(seed=1)
        env.step({"attacker_0": np.zeros(3, np.float32)})


def test_parallel_api() -> None:
    parallel_api_test(KeepDeadDefenders(parallel_env(**LETHAL)), num_cycles=200)
