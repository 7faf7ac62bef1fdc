"""The P0 rewards without the coin flip (issue 28): the HVU's conditional survival along the path."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from swarm_env.envs.episode import EngagementCore, critic_dim, critic_observations, make_config
from swarm_env.envs.vec_env import HVUDefenseVecEnv

# a fight that decides the HVU's fate inside 10 s, with a survival far from 0 and 1
FIGHT = dict(t_final=10.0, lambda_a=0.6, lambda_d=1.0, attacker_distance=14.0)


def _episode(reward: str, batch: int, seed: int = 0, **kw):
    """Run B engagements to t_f with a fixed pursuit-ish action; (summed rewards, final state)."""
    cfg = make_config("small_20v5", mode="P0", reward=reward, compile=False, **FIGHT, **kw)
    core = EngagementCore(cfg, batch_size=batch, seed=seed)
    core.reset(list(range(seed, seed + batch)))
    total = torch.zeros(batch, dtype=torch.float64)
    ended = torch.zeros(batch, dtype=torch.bool)
    n_terminated_alive_attackers = 0
    for _ in range(cfg.n_decisions):
        st = core.state
        toward = st.attacker_pos.mean(1, keepdim=True) - st.defender_pos  # every defender at the swarm centre
        res = core.decide(toward / toward.norm(dim=-1, keepdim=True).clamp(min=1e-9))
        total += torch.where(ended, 0.0, res.reward)
        n_terminated_alive_attackers += int((res.terminated & res.after.attacker_alive.any(-1)).sum())
        ended |= res.ended
    return total, core.state, n_terminated_alive_attackers


def _hvu_factor(st, sc) -> torch.Tensor:
    """1 - p_0 of one physics step from MODEL.md directly: prod over living attackers (1 - d_hvu_i dt)."""
    r2 = ((st.attacker_pos - st.hvu_pos[:, None]) ** 2).sum(-1).double()
    d = sc.lambda_a * torch.erfc(r2 / sc.sigma_a / math.sqrt(2.0))
    return torch.where(st.attacker_alive, 1.0 - d * sc.dt, 1.0).prod(-1)


def test_conditional_survival_episode_sum_is_the_paths_conditional_survival():
    """The rewards sum to C(t_f) - 1 where C is the product of the HVU's per-step factors along the
    realised path, computed here from MODEL.md's rate formula step by step, independently."""
    cfg = make_config("small_20v5", mode="P0", reward="conditional_survival", compile=False, dtype=torch.float64,
                      **FIGHT)
    sc = cfg.scenario
    core = EngagementCore(cfg, batch_size=16, seed=3)
    core.reset(list(range(16)))
    total = torch.zeros(16, dtype=torch.float64)
    prod = torch.ones(16, dtype=torch.float64)
    a = torch.zeros(16, sc.n_defenders, 3, dtype=torch.float64)
    a[..., 0] = 0.5
    for _ in range(cfg.n_decisions):
        # the same decision, physics step by physics step on a twin simulator with the same seeds
        twin = core.sim.__class__(sc, batch_size=16, seed=3, dtype=torch.float64)
        twin.set_state(core.state)
        twin._keys, twin._episode = core.sim._keys.clone(), core.sim._episode.clone()
        for _ in range(cfg.action_repeat):
            prod *= _hvu_factor(twin.state, sc)
            twin.step(a * sc.defender_max_accel)
        total += core.decide(a).reward
    assert float((total - (prod - 1.0)).abs().max()) < 1e-9, float((total - (prod - 1.0)).abs().max())
    # the HVU's destruction did not end any engagement, and some HVU was destroyed on the way
    assert not bool(core.state.hvu_alive.all())
    assert float(prod.min()) < 0.5 and float(prod.median()) < 0.99  # real damage, not a vanishing reward


@pytest.mark.parametrize("batch", [400, pytest.param(4000, marks=pytest.mark.slow)])
def test_conditional_survival_is_unbiased_for_the_bernoulli_survival(batch):
    """Mean of C(t_f) over runs = the fraction of runs whose HVU lives, within Monte Carlo error
    (a paired comparison on the same runs: the flag minus C has mean 0)."""
    total, st, _ = _episode("conditional_survival", batch=batch)
    c = total + 1.0
    alive = st.hvu_alive.double()
    assert 0.2 < float(alive.mean()) < 0.8  # a fight the HVU can lose either way
    diff = alive - c
    se = float(diff.std()) / math.sqrt(len(diff))
    assert abs(float(diff.mean())) < 4 * se, (float(alive.mean()), float(c.mean()), se)
    # and the Rao-Blackwellised estimate has the lower variance
    assert float(c.var()) < 0.5 * float(alive.var())


def test_log_survival_allowed_in_p0_sums_to_log_conditional_survival():
    total, st, _ = _episode("log_survival", batch=64)
    assert torch.isfinite(total).all()
    assert torch.allclose(total, st.hvu_log_q.double(), atol=1e-9)
    assert float(total.min()) < -0.1
    c_total, _, _ = _episode("conditional_survival", batch=64)
    assert torch.allclose(c_total, torch.expm1(total), atol=1e-9)


def test_coin_flip_reward_unchanged_and_hvu_death_still_terminates():
    total, st, _ = _episode("survival", batch=64)
    assert set(total.tolist()) <= {0.0, -1.0}
    assert torch.equal(total, st.hvu_alive.double() - 1.0)


def test_conditional_reward_only_the_attackers_end_terminates():
    _, _, n_bad = _episode("conditional_survival", batch=64)
    assert n_bad == 0  # a termination always had every attacker destroyed


@pytest.mark.parametrize("batch", [200, pytest.param(1500, marks=pytest.mark.slow)])
def test_expected_kills_shaping_matches_realised_kills_in_mean(batch):
    """attacker_shaping='expected': the episode's attacker term (expected kills per physics step)
    has the mean of the realised kills, with a smaller variance."""
    w = 0.1
    base, _, _ = _episode("conditional_survival", batch=batch, seed=7)
    exp_t, _, _ = _episode("conditional_survival", batch=batch, seed=7, shaping_attackers=w,
                            attacker_shaping="expected")
    real_t, st_r, _ = _episode("conditional_survival", batch=batch, seed=7, shaping_attackers=w)
    expected = (exp_t - base) / w
    realised = (real_t - base) / w
    assert torch.allclose(realised, 20 - st_r.attacker_alive.sum(-1).double(), atol=1e-9)
    d = expected - realised
    se = float(d.std()) / math.sqrt(len(d))
    assert float(realised.mean()) > 1.0
    assert abs(float(d.mean())) < 4 * se, (float(expected.mean()), float(realised.mean()), se)
    assert float(expected.var()) < float(realised.var())


def test_bad_reward_options_name_the_field():
    with pytest.raises(ValueError, match="reward must be one of 'survival', 'log_survival', 'conditional_survival'"):
        make_config(reward="hazard")
    with pytest.raises(ValueError, match="attacker_shaping must be one of 'realised', 'expected'"):
        make_config(attacker_shaping="mean")


def test_vecenv_conditional_observations_show_the_hvu_alive_and_critic_sees_c():
    env = HVUDefenseVecEnv(n_envs=32, layout="shared", seed=0, mode="P0", reward="conditional_survival",
                           critic_state=True, **FIGHT)
    spec = env.config.obs
    assert env.observation_space.shape == (critic_dim(spec),)
    env.reset()
    rng = np.random.default_rng(0)
    hvu_col = spec.obs_slices()["hvu_q"].start
    seen_c = []
    for _ in range(env.config.n_decisions):
        obs, _, _, _ = env.step(rng.uniform(-1, 1, (env.num_envs, 3)).astype(np.float32))
        live = np.abs(obs[:, : spec.obs_dim]).sum(-1) > 0  # a dead defender's own columns are zeros
        assert np.all(obs[live, hvu_col] == 1.0)  # the actor's view: the HVU alive
        seen_c.append(obs[live, spec.obs_dim].min())  # the critic's hvu slot: C(t)
    assert min(seen_c) < 0.99
    assert not bool(env.simulator.state.hvu_alive.all()) or min(seen_c) < 0.99


def test_critic_observations_layout():
    cfg = make_config("small_20v5", mode="P2", compile=False)
    core = EngagementCore(cfg, batch_size=3, seed=0)
    st = core.reset()
    x = critic_observations(st, cfg.obs)
    m = cfg.scenario.n_defenders
    assert x.shape == (3, m, critic_dim(cfg.obs))
    assert torch.equal(x[..., -m:], torch.eye(m, dtype=x.dtype).expand(3, m, m))
    assert torch.equal(x[:, 0, cfg.obs.obs_dim:-m], x[:, 1, cfg.obs.obs_dim:-m])  # the same global state
