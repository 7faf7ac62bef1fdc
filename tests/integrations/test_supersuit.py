"""SuperSuit 3.11: black_death_v3 and the SB3 vector wrappers over the ParallelEnv, through episode ends."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.integrations
ss = pytest.importorskip("supersuit")

from swarm_env import parallel_env  # noqa: E402

from . import LETHAL  # noqa: E402


def _venv(n=2):
    raw = parallel_env(**LETHAL)
    raw.reset(seed=0)  # SuperSuit's SB3 wrapper cannot seed; later resets continue this stream (deterministic)
    env = ss.black_death_v3(raw)
    return ss.concat_vec_envs_v1(ss.pettingzoo_env_to_vec_env_v1(env), n, num_cpus=0, base_class="stable_baselines3")


def test_black_death_concat_vec_envs_through_episode_ends():
    """black_death_v3's end test takes one step after the end: the env answers with empty dicts."""
    venv = _venv()
    assert venv.num_envs == 10  # 2 copies x 5 defenders
    obs = venv.reset()
    assert obs.shape == (10, 105)
    rng = np.random.default_rng(0)
    blacked, ends = False, 0
    for _ in range(45):  # two episodes of at most 20 decisions (+ black_death's extra step each)
        obs, rew, dones, _ = venv.step(rng.uniform(-1, 1, (10, 3)).astype(np.float32))
        assert np.isfinite(rew).all() and np.isfinite(obs).all()
        for copy in dones.reshape(2, 5):
            assert copy.all() or not copy.any()  # one episode end for all 5 defenders of a copy
        blacked |= bool((~obs.any(-1) & ~dones).any())  # a dead defender's zero observation
        ends += int(dones.sum()) // 5
    venv.close()
    assert ends >= 4, "each copy should reach two episode ends"
    assert blacked, "no defender died mid-episode"


def test_sb3_ppo_learns_on_it():
    import torch
    from stable_baselines3 import PPO

    venv = _venv()
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=80, n_epochs=1, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(2 * 32 * venv.num_envs)
    venv.close()
    # it trained through the wrapped env's episode ends: every timestep taken, the weights moved
    assert model.num_timesteps >= 2 * 32 * venv.num_envs
    assert any(not torch.equal(a, b.detach()) for a, b in zip(before, model.policy.parameters()))
