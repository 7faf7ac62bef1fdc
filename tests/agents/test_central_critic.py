"""The centralised-critic SB3 policy (issue 28): a decentralised actor, a critic on the global state."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

from agents.central_critic import CentralCriticPolicy, ValueNorm
from agents.policy import PolicyController
from swarm_env.envs.vec_env import HVUDefenseVecEnv
from train.config import load_train_config
from train.trainers import train

SMALL = dict(t_final=5.0, attacker_distance=10.0)


def _model(critic_dim="central", normalize_value=True):
    env = HVUDefenseVecEnv(n_envs=2, layout="shared", seed=0, critic_state=True, mode="P0",
                           reward="conditional_survival", **SMALL)
    d = env.config.obs.obs_dim
    pk = dict(actor_dim=d, critic_dim=None if critic_dim == "central" else d, normalize_value=normalize_value,
              net_arch=[32, 32])
    return PPO(CentralCriticPolicy, env, n_steps=8, batch_size=40, n_epochs=1, seed=0, policy_kwargs=pk), env


def test_actor_never_sees_the_global_features_the_critic_does():
    model, env = _model()
    obs = torch.as_tensor(env.reset())
    d = env.config.obs.obs_dim
    other = obs.clone()
    other[:, d:] = torch.randn_like(other[:, d:])  # new global state and ids, the same own observations
    pol = model.policy
    with torch.no_grad():
        a0 = pol.get_distribution(obs).distribution.mean
        a1 = pol.get_distribution(other).distribution.mean
        v0, v1 = pol.predict_values(obs), pol.predict_values(other)
        act0, _, _ = pol(obs, deterministic=True)
        act1, _, _ = pol(other, deterministic=True)
    assert torch.equal(a0, a1) and torch.equal(act0, act1)
    assert not torch.allclose(v0, v1)
    # and the own observation does move the actor
    mine = obs.clone()
    mine[:, :d] += 0.5
    with torch.no_grad():
        assert not torch.allclose(pol.get_distribution(mine).distribution.mean, a0)


def test_local_critic_reads_only_the_own_observation():
    model, env = _model(critic_dim="local")
    obs = torch.as_tensor(env.reset())
    d = env.config.obs.obs_dim
    other = obs.clone()
    other[:, d:] = torch.randn_like(other[:, d:])
    with torch.no_grad():
        assert torch.equal(model.policy.predict_values(obs), model.policy.predict_values(other))


def test_value_norm_preserves_outputs_and_gives_the_normalised_gradient():
    torch.manual_seed(0)
    vn = ValueNorm(torch.nn.Linear(4, 1), beta=0.5)
    x = torch.randn(16, 4)
    with torch.no_grad():
        before = vn(x)
    vn.update(np.array([3.0, 5.0, 7.0]))
    vn.update(np.array([10.0, 12.0]))
    with torch.no_grad():
        after = vn(x)
    assert torch.allclose(before, after, atol=1e-5)
    mean, std = vn.stats()
    assert float(mean) == pytest.approx((0.5 * 5 * 0.5 + 0.5 * 11) / (0.5 * 0.5 + 0.5), rel=1e-5)
    assert float(std) > 1.0
    # SB3's loss on the de-normalised value back-propagates the normalised loss's gradient
    r = torch.randn(16, 1) * 4 + 8
    vn.zero_grad()
    torch.nn.functional.mse_loss(r, vn(x)).backward()
    g_sb3 = vn.head.weight.grad.clone()
    vn.zero_grad()
    torch.nn.functional.mse_loss((r - mean) / std, vn.head(x)).backward()
    assert torch.allclose(g_sb3, vn.head.weight.grad, atol=1e-5)
    with pytest.raises(ValueError, match="NaN"):
        vn.update(np.array([np.nan]))


def test_critic_state_needs_the_shared_layout():
    with pytest.raises(ValueError, match="critic_state=True extends the shared layout"):
        HVUDefenseVecEnv(n_envs=2, layout="centralised", critic_state=True)


def test_config_refuses_a_central_critic_outside_shared_ppo():
    with pytest.raises(Exception, match=r"policy\.critic: central"):
        load_train_config({"algo": "sac", "policy": {"critic": "central"}})
    with pytest.raises(Exception, match=r"policy\.critic: central"):
        load_train_config({"algo": "ppo", "layout": "centralised", "policy": {"critic": "central"}})


CENTRAL = {
    "name": "tiny_central",
    "scenario": "small_20v5",
    "scenario_overrides": SMALL,
    "algo_kwargs": {"n_steps": 8, "batch_size": 80, "n_epochs": 2},
    "policy": {"critic": "central", "value_norm": True, "residual": "greedy", "net_arch": [32, 32]},
    "env": {"mode": "P0", "reward": "conditional_survival", "shaping_attackers": 0.02, "attacker_shaping": "expected"},
    "normalize": {"obs": False},
    "n_envs": 4,
    "total_timesteps": 320,
    "eval": {"freq": 160, "episodes": 8},
    "checkpoint": {"freq": 160},
}


def test_train_a_central_critic_run_and_load_it(tmp_path):
    out = tmp_path / "run"
    res = train(load_train_config(CENTRAL), out, progress=False)
    assert res["timesteps"] == 320
    ctrl = PolicyController.load(out, best=False)  # the final policy (best may be the residual's base at 0)
    assert ctrl.critic_state
    pol = ctrl.model
    assert isinstance(pol, CentralCriticPolicy)
    # the running statistics were trained (two rollouts) and saved with the weights
    assert float(pol.value_net.debias) > 0
    from swarm_env import load_scenario
    from train.evaluation import evaluate_controller

    ev = evaluate_controller(ctrl, load_scenario("small_20v5", **SMALL), mode="P0", runs=4, seed=0, layout_seed=0)
    assert 0 <= ev["hvu_survival"]["mean"] <= 1
