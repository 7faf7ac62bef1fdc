"""The batched SB3 VecEnv: equality with separate ParallelEnvs, done signals, seeding, PPO."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

from swarm_env.envs.gym_env import HVUDefenseGymEnv
from swarm_env.envs.hvu_defense_v0 import parallel_env
from swarm_env.envs.vec_env import HVUDefenseVecEnv

FIGHT = dict(t_final=10.0, lambda_a=1.0, lambda_d=1.0, attacker_distance=14.0)
M = 5


@pytest.mark.parametrize("mode", ["P0", "P2", "P3"])
def test_equals_separate_parallel_envs(mode):
    """Same seeds and actions: identical observations, rewards, dones, terminal observations of the
    living defenders, over several auto-resets and through individual deaths; a departed defender's
    slot (gone from the ParallelEnv's agents) keeps the dead observation and the team reward until
    its engagement ends."""
    b, s = 4, 11
    venv = HVUDefenseVecEnv(b, mode=mode, **FIGHT)
    assert venv.seed(s)[:: M] == [s + i for i in range(b)]
    ov = venv.reset()
    envs = [parallel_env(mode=mode, **FIGHT) for _ in range(b)]
    obs = [e.reset(seed=s + i)[0] for i, e in enumerate(envs)]
    rng = np.random.default_rng(0)
    deaths = resets = dead_steps = 0
    for _ in range(50):  # 2.5 episodes
        a = rng.uniform(-1.2, 1.2, (b * M, 3)).astype(np.float32)
        ov_next, rv, dv, iv = venv.step(a)
        for i, e in enumerate(envs):
            for k in range(M):
                name, slot = f"defender_{k}", i * M + k
                if name in e.agents:
                    np.testing.assert_allclose(ov[slot], obs[i][name], atol=1e-6)
                else:
                    assert not ov[slot].any()  # absorbing dead observation
            acting = list(e.agents)
            o, r, te, tr, _ = e.step({n: a[i * M + int(n.split("_")[1])] for n in acting})
            over = not e.agents
            team = next(iter(r.values()))
            for k in range(M):
                name, slot = f"defender_{k}", i * M + k
                assert rv[slot] == pytest.approx(team, abs=1e-6)  # every slot: the team reward
                assert dv[slot] == over  # every slot: done when the engagement ends, not at a death
                if name not in acting:
                    dead_steps += 1
                    if over:
                        assert not iv[slot]["terminal_observation"].any()
                    continue
                deaths += int(te[name] and not over)
                if dv[slot]:
                    assert iv[slot]["TimeLimit.truncated"] == any(tr.values())
                    term = iv[slot]["terminal_observation"]
                    if term.any():
                        np.testing.assert_allclose(term, o[name], atol=1e-6)
                    else:  # died in the last decision: the dead observation
                        assert o[name][6] == 0.0
            if over:
                o, _ = e.reset()
                resets += 1
            obs[i] = o
        ov = ov_next
    assert resets >= 2 * b
    if mode != "P2":
        assert deaths > 0 and dead_steps > 0


def test_done_and_truncation_signals_around_a_death_and_at_t_final():
    venv = HVUDefenseVecEnv(1, mode="P0", **FIGHT)
    venv.seed(3)  # engagement seed 3: defender deaths, HVU survives to t_f (see test_pettingzoo)
    venv.reset()
    rng = np.random.default_rng(0)
    dead: set[int] = set()
    for step in range(20):
        a = rng.uniform(-1.2, 1.2, (M, 3)).astype(np.float32)
        obs, rew, done, info = venv.step(a)
        alive = venv.simulator.state.defender_alive[0]
        assert np.all(rew == rew[0])  # the team reward in every slot, the dead included
        if step < 19:
            assert not done.any()  # a death does not end the slot's episode
            for k in range(M):
                if not bool(alive[k]):
                    dead.add(k)
                    assert not obs[k].any()
                else:
                    assert obs[k].any()
        else:  # t_f: every slot done and truncated, the dead ones with the dead observation; reset
            assert done.all() and all(i["TimeLimit.truncated"] is True for i in info)
            for k in dead:
                assert not info[k]["terminal_observation"].any()
            assert int(venv.simulator.state.step[0]) == 0
            assert obs.any(axis=1).all()  # every slot back alive
    assert dead


@pytest.mark.parametrize("critic_state", [False, True])
def test_every_slot_returns_the_team_return_through_deaths(critic_state):
    """Issue 28: a slot's episode return is its engagement's team return, also for a defender that
    died early (ending the slot at its death, reward 0 afterwards, let a dying defender escape the
    HVU's later losses: PPO learned to lose defenders). Dead critic rows keep the global state."""
    b = 3
    venv = HVUDefenseVecEnv(b, mode="P0", reward="conditional_survival", critic_state=critic_state, **FIGHT)
    venv.seed(3)
    venv.reset()
    d = venv.config.obs.obs_dim
    rng = np.random.default_rng(0)
    slot_ret = np.zeros(b * M)
    team_ret = np.zeros(b)
    core_reward = venv._core.decide
    seen = {}

    def decide(a, view="defenders"):
        res = core_reward(a, view=view)
        seen["team"] = res.reward.numpy().copy()
        return res

    venv._core.decide = decide
    ended = np.zeros(b, bool)
    deaths = 0
    for _ in range(20):  # t_f = 10 s: 20 decisions, one episode each
        obs, rew, done, _ = venv.step(rng.uniform(-1.2, 1.2, (b * M, 3)).astype(np.float32))
        st = venv.simulator.state
        slot_ret += np.where(np.repeat(ended, M), 0.0, rew)
        team_ret += np.where(ended, 0.0, seen["team"])
        newly = done.reshape(b, M)
        assert np.all(newly == newly[:, :1])  # the slots of an engagement end together
        if not newly[:, 0].all():
            alive = st.defender_alive.reshape(-1).numpy()
            deaths += int((~alive).sum())
            if critic_state and (~alive).any():  # a dead row: own columns zero, the state and the id kept
                rows = obs[~alive]
                assert not rows[:, :d].any() and rows[:, d:].any()
        ended |= newly[:, 0]
    assert ended.all() and deaths > 0
    np.testing.assert_allclose(slot_ret, np.repeat(team_ret, M), atol=1e-5)


def test_termination_is_not_truncation():
    venv = HVUDefenseVecEnv(1, mode="P0", **FIGHT)
    venv.seed(0)  # HVU destroyed before t_f
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(20):
        _, rew, done, info = venv.step(rng.uniform(-1.2, 1.2, (M, 3)).astype(np.float32))
        if done.any():
            break
    assert done.all() and all(i["TimeLimit.truncated"] is False for i in info)
    assert rew[0] == -1.0


def test_centralised_layout_equals_gym_env():
    b, s = 3, 5
    venv = HVUDefenseVecEnv(b, layout="centralised", mode="P0", **FIGHT)
    assert venv.num_envs == b and venv.action_space.shape == (15,)
    venv.seed(s)
    ov = venv.reset()
    envs = [HVUDefenseGymEnv(mode="P0", **FIGHT) for _ in range(b)]
    obs = [e.reset(seed=s + i)[0] for i, e in enumerate(envs)]
    rng = np.random.default_rng(1)
    for _ in range(45):
        a = rng.uniform(-1, 1, (b, 15)).astype(np.float32)
        nxt, rv, dv, iv = venv.step(a)
        for i, e in enumerate(envs):
            np.testing.assert_allclose(ov[i], obs[i], atol=1e-6)
            o, r, te, tr, _ = e.step(a[i])
            assert rv[i] == pytest.approx(r, abs=1e-6) and dv[i] == (te or tr)
            if dv[i]:
                np.testing.assert_allclose(iv[i]["terminal_observation"], o, atol=1e-6)
                assert iv[i]["TimeLimit.truncated"] == tr
                o, _ = e.reset()
            obs[i] = o
        ov = nxt


def test_observations_inside_space():
    venv = HVUDefenseVecEnv(8, mode="P3", **FIGHT)
    venv.seed(0)
    obs = venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(25):
        assert obs.dtype == np.float32 and all(venv.observation_space.contains(o) for o in obs)
        obs, _, done, info = venv.step(rng.uniform(-2, 2, (40, 3)).astype(np.float32))
        for i in np.flatnonzero(done):
            assert venv.observation_space.contains(info[i]["terminal_observation"])


def test_bad_input_and_rng(global_rngs_untouched):
    venv = HVUDefenseVecEnv(2, t_final=2.0)
    with pytest.raises(RuntimeError, match="reset"):
        venv.step(np.zeros((10, 3)))
    with global_rngs_untouched(0):
        venv.seed()
        venv.reset()
        venv.step(np.zeros((10, 3)))
    before = venv.simulator.state.defender_pos.clone()
    bad = np.zeros((10, 3))
    bad[7, 1] = math.inf
    with pytest.raises(ValueError, match="engagement 1, defender_2"):
        venv.step(bad)
    with pytest.raises(ValueError, match="shape"):
        venv.step(np.zeros((9, 3)))
    assert torch.equal(before, venv.simulator.state.defender_pos)
    with pytest.raises(ValueError, match="multiple of action_repeat"):
        HVUDefenseVecEnv(2, t_final=5.25)
    with pytest.raises(ValueError, match="layout"):
        HVUDefenseVecEnv(2, layout="grid")


def _train(seed: int) -> tuple[torch.Tensor, np.ndarray]:
    venv = VecNormalize(VecMonitor(HVUDefenseVecEnv(2, mode="P0", **FIGHT)))
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=160, n_epochs=2, seed=seed, device="cpu",
                policy_kwargs=dict(net_arch=[32, 32]))
    model.learn(total_timesteps=2560)
    params = torch.cat([p.detach().flatten() for p in model.policy.parameters()])
    return params, venv.obs_rms.mean.copy()


def test_ppo_seeded_runs_repeat_exactly():
    p1, m1 = _train(0)
    p2, m2 = _train(0)
    assert torch.equal(p1, p2)
    np.testing.assert_array_equal(m1, m2)
