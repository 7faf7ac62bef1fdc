"""PettingZoo faces: API tests, seeding, episode ends, rewards, bad input."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pettingzoo
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from pettingzoo.test import api_test, max_cycles_test, parallel_api_test, parallel_seed_test

import swarm_env
from swarm_env import hvu_defense_v0
from swarm_env.envs.hvu_defense_v0 import env as aec_env
from swarm_env.envs.hvu_defense_v0 import parallel_env

SHORT = dict(t_final=5.0)
# a close, lethal fight: deaths within a few seconds
FIGHT = dict(t_final=10.0, lambda_a=1.0, lambda_d=1.0, attacker_distance=14.0)


def _random_actions(env, rng):
    return {a: rng.uniform(-1.2, 1.2, 3).astype(np.float32) for a in env.agents}


def _run(env, seed, action_seed=0, max_steps=10_000):
    rng = np.random.default_rng(action_seed)
    obs, infos = env.reset(seed=seed)
    trace = [(obs, infos)]
    for _ in range(max_steps):
        if not env.agents:
            break
        trace.append(env.step(_random_actions(env, rng)))
    return trace


def _assert_same_trace(t1, t2):
    assert len(t1) == len(t2)
    for a, b in zip(t1, t2):
        for x, y in zip(a, b):
            assert x.keys() == y.keys()
            for k in x:
                if isinstance(x[k], dict):
                    assert x[k] == y[k]
                else:
                    np.testing.assert_array_equal(np.asarray(x[k]), np.asarray(y[k]))


# -- library tests ------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["P0", "P2", "P3"])
def test_parallel_api(mode):
    parallel_api_test(parallel_env(mode=mode, **FIGHT), num_cycles=100)


@pytest.mark.parametrize("mode", ["P0", "P1"])
def test_aec_api(mode):
    api_test(aec_env(mode=mode, **FIGHT), num_cycles=100)


def test_parallel_seed():
    parallel_seed_test(lambda: parallel_env(mode="P0", **SHORT))


def test_max_cycles():
    max_cycles_test(hvu_defense_v0)


def test_registered():
    assert "swarm_env/HVUDefense-v0" in pettingzoo.parallel_registry
    e = pettingzoo.make("parallel", "swarm_env/HVUDefense-v0", mode="P1", t_final=1.0)
    assert isinstance(e, hvu_defense_v0.raw_env)
    assert e.scenario.mode == "P1"
    a = pettingzoo.make("aec", "swarm_env/HVUDefense-v0", t_final=1.0)
    assert isinstance(a, pettingzoo.AECEnv)
    assert swarm_env.parallel_env is parallel_env


# -- determinism ---------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["P0", "P3"])
def test_full_episode_determinism(mode):
    t1 = _run(parallel_env(mode=mode, **FIGHT), seed=3)
    t2 = _run(parallel_env(mode=mode, **FIGHT), seed=3)
    assert len(t1) == 21
    _assert_same_trace(t1, t2)
    # another seed gives another episode; reset() without a seed continues the stream
    t3 = _run(parallel_env(mode=mode, **FIGHT), seed=4)
    assert not np.array_equal(t1[0][0]["defender_0"], t3[0][0]["defender_0"])
    e = parallel_env(mode=mode, **FIGHT)
    first, _ = e.reset(seed=3)
    again, _ = e.reset()
    assert not np.array_equal(first["defender_0"], again["defender_0"])
    back, _ = e.reset(seed=3)
    np.testing.assert_array_equal(first["defender_0"], back["defender_0"])


def test_global_rngs_untouched(global_rngs_untouched):
    with global_rngs_untouched():  # the context manager asserts the three global states are unchanged
        e = parallel_env(mode="P0", **SHORT)
        trace = _run(e, seed=0)
        e.reset()
    assert len(trace) > 2  # episodes were really stepped inside the block


# -- episode ends ------------------------------------------------------------------------------
def test_truncation_at_t_final_and_short_last_decision():
    e = parallel_env(mode="P2", t_final=5.25)  # 105 physics steps: 10 decisions of 10, one of 5
    e.reset(seed=0)
    n = 0
    while e.agents:
        _, _, term, trunc, info = e.step({a: np.zeros(3) for a in e.agents})
        n += 1
    assert n == 11
    assert all(trunc.values()) and not any(term.values())
    assert int(e.simulator.state.step[0]) == 105
    assert info["defender_0"]["t"] == pytest.approx(5.25, abs=1e-4)


@pytest.mark.parametrize("extra", [{}, {"defender_0": np.zeros(3)}])
def test_step_after_end_returns_empty_dicts(extra):
    """PettingZoo's convention (its aec_to_parallel wrapper); strict=True keeps the error."""
    e = parallel_env(mode="P2", max_cycles=2)
    _run(e, seed=0)
    snap = _snapshot(e)
    assert e.step(dict(extra)) == ({}, {}, {}, {}, {})
    assert _same(snap, _snapshot(e)) and e.agents == []
    with pytest.raises(ValueError, match="attacker_1"):  # a name that never existed is still an error
        e.step({"attacker_1": np.zeros(3)})
    e.reset(seed=0)
    assert len(e.agents) == 5
    s = parallel_env(mode="P2", max_cycles=2, strict=True)
    _run(s, seed=0)
    with pytest.raises(RuntimeError, match="ended"):
        s.step(dict(extra))


def _run_all_agents(env, seed, departed_action, action_seed=0):
    """Like :func:`_run`, but every step also sends ``departed_action`` for each departed agent."""
    rng = np.random.default_rng(action_seed)
    obs, infos = env.reset(seed=seed)
    trace = [(obs, infos)]
    while env.agents:
        acts = _random_actions(env, rng)
        acts.update({a: departed_action for a in env.possible_agents if a not in acts})
        trace.append(env.step(acts))
    return trace



@settings(max_examples=10, deadline=None)
@given(departed=st.one_of(st.sampled_from([None, "abc", math.nan, [0.0, 1.0]]),
                          st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3)))
def test_actions_of_departed_agents_ignored(departed):
    """What TorchRL's PettingZooWrapper(use_mask=True), BenchMARL and AgileRL send after a death:
    any action of a departed agent (even NaN or misshapen) is dropped, the episode is unchanged."""
    ref = _run(parallel_env(mode="P0", **FIGHT), seed=3)
    got = _run_all_agents(parallel_env(mode="P0", **FIGHT), seed=3, departed_action=departed)
    assert any(len(step[0]) < 5 for step in ref[1:-1]), "the fight should kill a defender mid-episode"
    _assert_same_trace(ref, got)


def test_strict_rejects_actions_of_departed_agents():
    e = parallel_env(mode="P0", strict=True, **FIGHT)
    rng = np.random.default_rng(0)
    e.reset(seed=3)
    while len(e.agents) == 5:
        e.step(_random_actions(e, rng))
    gone = sorted(set(e.possible_agents) - set(e.agents))[0]
    snap = _snapshot(e)
    acts = _random_actions(e, rng)
    acts[gone] = np.zeros(3)
    with pytest.raises(ValueError, match=f"no longer active.*{gone}.*strict=True"):
        e.step(acts)
    assert _same(snap, _snapshot(e))
    with pytest.raises(TypeError, match="strict"):
        parallel_env(strict="yes")


def test_max_cycles_kwarg_truncates():
    e = parallel_env(mode="P2", max_cycles=3)
    e.reset(seed=0)
    for i in range(3):
        _, _, _, trunc, _ = e.step({a: np.zeros(3) for a in e.agents})
        assert all(trunc.values()) == (i == 2)
    assert e.agents == []


@pytest.mark.parametrize("mode,seed", [("P0", 3), ("P3", 1), ("P3", 5)])
def test_deaths_leave_agents(mode, seed):
    e = parallel_env(mode=mode, **FIGHT)
    rng = np.random.default_rng(0)
    e.reset(seed=seed)
    dead_seen = set()
    while e.agents:
        before = list(e.agents)
        obs, rew, term, trunc, info = e.step(_random_actions(e, rng))
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(info) == set(before)
        q = e.simulator.state.defender_q[0]
        alive = e.simulator.state.defender_alive[0]
        for a in before:
            k = int(a.split("_")[1])
            if term[a]:
                ended_all = not any(e.simulator.state.attacker_alive[0]) or (mode == "P0" and not info[a]["hvu_alive"])
                assert ended_all or not bool(alive[k])
                if not ended_all:
                    dead_seen.add(a)
                    assert a not in e.agents
                    assert float(obs[a][6]) == pytest.approx(float(q[k]))
                    if mode == "P3":
                        assert float(q[k]) < 0.5
            assert not (term[a] and trunc[a])
        assert len({float(r) for r in rew.values()}) == 1  # one team reward
    assert dead_seen, "the lethal scenario should kill at least one defender"


def test_hvu_destroyed_terminates_all_in_p0():
    trace = _run(parallel_env(mode="P0", **FIGHT), seed=0)
    _, rew, term, trunc, info = trace[-1]
    assert len(trace) - 1 < 20  # before t_f
    assert all(term.values()) and not any(trunc.values())
    assert not info["defender_0"]["hvu_alive"] and next(iter(rew.values())) == -1.0


@pytest.mark.parametrize("mode", ["P1", "P2"])
def test_nobody_leaves_in_p1_p2(mode):
    trace = _run(parallel_env(mode=mode, **FIGHT), seed=1)
    assert len(trace) == 21
    for obs, _, term, trunc, _ in trace[1:-1]:
        assert len(obs) == 5 and not any(term.values()) and not any(trunc.values())
    assert all(trace[-1][3].values())


@pytest.mark.parametrize("mode", ["P0", "P1", "P2", "P3"])
def test_reward_sums_to_minus_hvu_loss(mode):
    e = parallel_env(mode=mode, **FIGHT)
    trace = _run(e, seed=2)
    total = sum(next(iter(step[1].values())) for step in trace[1:])
    q0 = float(e.simulator.state.hvu_q[0])
    assert total == pytest.approx(-(1.0 - q0), abs=1e-6)
    assert all(isinstance(r, float) for step in trace[1:] for r in step[1].values())


def test_shaping_weights():
    base = _run(parallel_env(mode="P2", **FIGHT), seed=2)
    shaped = _run(parallel_env(mode="P2", shaping_attackers=1.0, shaping_defenders=0.5, **FIGHT), seed=2)
    e = parallel_env(mode="P2", **FIGHT)
    _run(e, seed=2)
    s = e.simulator.state
    extra = (20 - float(s.attacker_q.sum())) - 0.5 * (5 - float(s.defender_q.sum()))
    tot_b = sum(next(iter(x[1].values())) for x in base[1:])
    tot_s = sum(next(iter(x[1].values())) for x in shaped[1:])
    assert tot_s - tot_b == pytest.approx(extra, abs=1e-5)
    assert extra != 0


def test_log_survival_reward_sums_to_log_q0():
    """reward='log_survival': the episode's rewards sum to log Q_0(t_f), which stays informative where
    Q_0 itself (the default reward's sum is Q_0(t_f) - 1) has all but vanished."""
    e = parallel_env(mode="P2", reward="log_survival", **FIGHT)
    trace = _run(e, seed=2)
    total = sum(next(iter(x[1].values())) for x in trace[1:])
    log_q0 = float(e.simulator.state.hvu_log_q[0])
    assert total == pytest.approx(log_q0, rel=1e-9, abs=1e-9)
    assert log_q0 < -0.1  # the fight happened: the HVU took real damage
    default = _run(parallel_env(mode="P2", **FIGHT), seed=2)
    assert sum(next(iter(x[1].values())) for x in default[1:]) == pytest.approx(math.expm1(log_q0), abs=1e-5)


def test_log_survival_reward_in_p0_and_unknown_reward():
    # P0: the log of the HVU's conditional survival along the path (tests/swarm_env/envs/test_episode.py)
    e = parallel_env(mode="P0", reward="log_survival", **FIGHT)
    trace = _run(e, seed=2)
    total = sum(next(iter(x[1].values())) for x in trace[1:])
    assert math.isfinite(total) and total == pytest.approx(float(e.simulator.state.hvu_log_q[0]), abs=1e-9)
    with pytest.raises(ValueError, match="reward must be one of 'survival', 'log_survival', 'conditional_survival'"):
        parallel_env(mode="P2", reward="hazard")


def test_observations_inside_spaces_whole_episodes():
    for mode in ("P0", "P1", "P2", "P3"):
        e = parallel_env(mode=mode, **FIGHT)
        for seed in (0, 1):
            for step in _run(e, seed=seed, action_seed=seed):
                for a, o in step[0].items():
                    assert o.dtype == np.float32
                    assert e.observation_space(a).contains(o), (mode, a)
                assert e.state_space.contains(e.state())


def test_state_and_infos():
    e = parallel_env(mode="P0", **SHORT)
    _, infos = e.reset(seed=0)
    s = e.state()
    assert s.shape == e.state_space.shape == (2 + 8 * 25,)
    assert infos["defender_0"]["hvu_q"] == 1.0 and infos["defender_0"]["attackers_alive"] == 20
    assert e.observation_space("defender_0") is e.observation_space("defender_0")
    assert e.observation_space("defender_0").shape == (105,)


# -- bad input ---------------------------------------------------------------------------------
def _snapshot(e):
    s = e.simulator.state
    return {f: getattr(s, f).clone() for f in ("attacker_pos", "defender_pos", "defender_vel", "hvu_q", "step")}


def _same(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


def test_step_before_reset():
    e = parallel_env(**SHORT)
    with pytest.raises(RuntimeError, match="reset"):
        e.step({})
    with pytest.raises(RuntimeError, match="reset"):
        e.state()


def test_missing_and_unknown_agents():
    e = parallel_env(**SHORT)
    e.reset(seed=0)
    snap = _snapshot(e)
    acts = {a: np.zeros(3) for a in e.agents}
    del acts["defender_3"]
    with pytest.raises(ValueError, match="defender_3"):
        e.step(acts)
    acts["defender_3"] = np.zeros(3)
    acts["attacker_9"] = np.zeros(3)
    with pytest.raises(ValueError, match="attacker_9"):
        e.step(acts)
    with pytest.raises(ValueError, match="dict"):
        e.step([np.zeros(3)] * 5)
    assert _same(snap, _snapshot(e))


@settings(max_examples=25, deadline=None)
@given(agent=st.integers(0, 4), comp=st.integers(0, 2), bad=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_non_finite_action_rejected(agent, comp, bad):
    e = parallel_env(**SHORT)
    e.reset(seed=0)
    snap = _snapshot(e)
    acts = {a: np.zeros(3, np.float32) for a in e.agents}
    acts[f"defender_{agent}"][comp] = bad
    with pytest.raises(ValueError, match=f"defender_{agent}"):
        e.step(acts)
    assert _same(snap, _snapshot(e))
    e.step({a: np.zeros(3) for a in e.agents})  # still usable


@pytest.mark.parametrize("bad", [np.zeros(2), np.zeros((3, 1)), np.zeros(4), "abc", None])
def test_wrong_shape_rejected(bad):
    e = parallel_env(**SHORT)
    e.reset(seed=0)
    snap = _snapshot(e)
    acts = {a: np.zeros(3) for a in e.agents}
    acts["defender_1"] = bad
    with pytest.raises(ValueError, match="defender_1"):
        e.step(acts)
    assert _same(snap, _snapshot(e))


@settings(max_examples=20, deadline=None)
@given(scale=st.floats(1.0, 1e6), signs=st.lists(st.sampled_from([-1.0, 1.0]), min_size=3, max_size=3))
def test_out_of_bounds_clipped(scale, signs):
    a = np.array(signs) * scale
    e1, e2 = parallel_env(**SHORT), parallel_env(**SHORT)
    e1.reset(seed=0)
    e2.reset(seed=0)
    o1 = e1.step({k: a for k in e1.agents})[0]
    o2 = e2.step({k: np.clip(a, -1, 1) for k in e2.agents})[0]
    for k in o1:
        np.testing.assert_array_equal(o1[k], o2[k])


@pytest.mark.parametrize("face", ["parallel", "aec", "gym", "vec"])
def test_unknown_kwarg_in_pythons_wording(face):
    """TorchRL's GymEnv passes frameskip=1 and retries without it only on Python's own words."""
    import gymnasium

    from swarm_env.envs.vec_env import make_vec_env

    make = {"parallel": parallel_env, "aec": aec_env, "vec": make_vec_env,
            "gym": lambda **kw: gymnasium.make("swarm_env/HVUDefense-v0", **kw)}[face]
    with pytest.raises(TypeError, match="unexpected keyword argument 'frameskip'") as err:
        make(frameskip=1, **SHORT)
    assert "action_repeat" in str(err.value) and "lambda_a" in str(err.value)  # the known ones
    with pytest.raises(TypeError, match="unexpected keyword argument 'a_typo' and an unexpected keyword argument 'b_typo'"):
        make(b_typo=1, a_typo=2)


def test_render_fps_one_value():
    """The class's render_fps is the default decision rate; an instance's is its own."""
    from swarm_env.envs.gym_env import HVUDefenseGymEnv

    for cls in (hvu_defense_v0.raw_env, HVUDefenseGymEnv):
        assert cls.metadata["render_fps"] == cls(**SHORT).metadata["render_fps"] == 2  # 1 / (10 * 0.05 s)
        assert cls(action_repeat=5, **SHORT).metadata["render_fps"] == 4
        assert cls.metadata["render_fps"] == 2  # the class's dict is not changed by an instance


def test_unknown_kwarg_named():
    with pytest.raises(TypeError, match="lambda_typo"):
        parallel_env(lambda_typo=1.0)
    with pytest.raises(ValueError, match="action_repeat"):
        parallel_env(action_repeat=0)
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env(render_mode="video")
    e = parallel_env(scenario="paper_50v50", n_attackers=7, action_repeat=4, k_attackers=2, k_defenders=1)
    assert e.scenario.n_attackers == 7 and len(e.possible_agents) == 50
    assert e.observation_space("defender_0").shape == (9 + 8 * 3,)


def test_aec_bad_input():
    e = aec_env(**SHORT)
    e.reset(seed=0)
    with pytest.raises(ValueError, match="defender_0"):
        e.step(np.array([np.nan, 0, 0], np.float32))
    with pytest.raises(ValueError, match="defender_0"):
        e.step(np.zeros(5, np.float32))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        e.step(np.array([3.0, 0, 0], np.float32))  # clipped
    assert e.agent_selection == "defender_1"
