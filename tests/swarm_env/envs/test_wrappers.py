"""KeepDeadDefenders: a fixed set of agents per episode over P0 deaths, PettingZoo's API test."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from swarm_env import parallel_env
from swarm_env.envs.wrappers import KeepDeadDefenders

LETHAL = dict(mode="P0", t_final=10.0, lambda_a=3.0, lambda_d=1.0, attacker_distance=14.0)


def test_dead_defenders_stay_until_the_end_with_zero_observation_and_the_team_reward() -> None:
    env = KeepDeadDefenders(parallel_env(**LETHAL))
    obs, _ = env.reset(seed=0)
    everyone = list(env.possible_agents)
    assert env.agents == everyone
    rng = np.random.default_rng(0)
    seen_dead, seen_team, steps = False, False, 0
    while env.agents:
        dead = [a for a in everyone if a not in env.unwrapped.agents]
        obs, rew, term, trunc, _ = env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents})
        steps += 1
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(everyone)
        team = rew[everyone[0]]
        assert all(rew[a] == team for a in everyone)  # the team reward, the dead included (issue 28)
        for a in dead:
            seen_dead = True
            assert not obs[a].any()
        if dead and team != 0.0:
            seen_team = True
        if env.agents:
            assert not any(term.values()) and not any(trunc.values())
        else:  # the end: every agent is told, each exactly once
            assert all(term[a] or trunc[a] for a in everyone)
            assert all(term[a] and not trunc[a] for a in dead)
    assert seen_dead, "no defender died: the test did not test death masking"
    assert seen_team, "no team reward reached a dead defender: the test did not test it"
    assert env.step({}) == ({}, {}, {}, {}, {})
    with pytest.raises(ValueError, match="not in this episode"):
        env.reset(seed=1)
        env.step({"attacker_0": np.zeros(3, np.float32)})


def test_parallel_api() -> None:
    parallel_api_test(KeepDeadDefenders(parallel_env(**LETHAL)), num_cycles=200)


def test_keep_dead_is_a_constructor_option_of_every_pettingzoo_face() -> None:
    """``parallel_env(keep_dead=True)`` is the wrapper around the env: the same trace as wrapping it by
    hand, through P0 deaths; ``pettingzoo.make`` and the AEC view take it too; the default keeps
    PettingZoo's rule (the dead leave ``agents``)."""
    import pettingzoo

    from swarm_env import ENV_ID
    from swarm_env.envs.hvu_defense_v0 import env as aec_env

    def trace(env):
        obs, _ = env.reset(seed=0)
        rng = np.random.default_rng(0)
        out = [(sorted(env.agents), obs)]
        while env.agents:
            step = env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents})
            out.append((sorted(env.agents), *step))
        return out

    opt = parallel_env(keep_dead=True, **LETHAL)
    assert isinstance(opt, KeepDeadDefenders) and opt.simulator is opt.unwrapped.simulator
    got, want = trace(opt), trace(KeepDeadDefenders(parallel_env(**LETHAL)))
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        assert g[0] == w[0]
        for dg, dw in zip(g[1:], w[1:], strict=True):
            assert dg.keys() == dw.keys()
            for a in dg:
                if isinstance(dg[a], np.ndarray):
                    np.testing.assert_array_equal(dg[a], dw[a])
                else:
                    assert dg[a] == dw[a]
    everyone = sorted(opt.possible_agents)
    assert all(agents == everyone for agents, *_ in got[:-1])  # nobody left mid-episode
    plain = trace(parallel_env(**LETHAL))
    assert any(len(agents) < len(everyone) for agents, *_ in plain[:-1]), "no death: the test tests nothing"
    assert isinstance(pettingzoo.make("parallel", ENV_ID, keep_dead=True, **LETHAL), KeepDeadDefenders)
    assert not isinstance(parallel_env(**LETHAL), KeepDeadDefenders)
    layers, e = [], aec_env(keep_dead=True, **LETHAL)
    while e is not None:
        layers.append(type(e).__name__)
        e = getattr(e, "env", None)
    assert "KeepDeadDefenders" in layers, layers  # the AEC view of the option's ParallelEnv
    with pytest.raises(TypeError, match="keep_dead must be True or False"):
        parallel_env(keep_dead="yes")


def test_keep_dead_passes_the_aec_api_test() -> None:
    from pettingzoo.test import api_test

    from swarm_env.envs.hvu_defense_v0 import env as aec_env

    api_test(aec_env(keep_dead=True, **LETHAL), num_cycles=100)
