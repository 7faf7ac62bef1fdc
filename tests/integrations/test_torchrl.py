"""TorchRL 0.14: the PettingZoo wrapper with masks through P0 deaths, and GymEnv by id."""

from __future__ import annotations

import warnings

import pytest
import torch

pytestmark = pytest.mark.integrations
torchrl_envs = pytest.importorskip("torchrl.envs")

from torchrl.envs.utils import check_env_specs  # noqa: E402

from swarm_env import ENV_ID, parallel_env  # noqa: E402

from . import LETHAL  # noqa: E402


def _pettingzoo(**kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "tested with PettingZoo 1.24.3"
        return torchrl_envs.PettingZooWrapper(parallel_env(**LETHAL, **kwargs), use_mask=True, done_on_any=False, seed=1)


def _still(td):
    """Stationary defenders (TorchRL's default random policy draws from torch's global generator)."""
    return td.set(("defender", "action"), torch.zeros(5, 3))


def test_pettingzoo_wrapper_with_masks_through_deaths_to_the_end():
    """TorchRL sends an action for every defender, dead ones included: they are ignored."""
    check_env_specs(_pettingzoo())
    env = _pettingzoo()  # a fresh one: its first episode is seed 1's, with deaths
    td = env.rollout(100, policy=_still, break_when_any_done=False, break_when_all_done=True)
    alive = td["next", "defender", "mask"].sum(-1).tolist()
    assert len(td) == 20 and bool(td["next", "done"][-1])  # to t_f = 10 s, 20 decisions
    assert min(alive[:-1]) < 5, f"no defender died before the end: {alive}"
    assert alive[-1] == 0  # everybody done at the end
    # the opt-in strict mode rejects those actions, which is what made TorchRL crash
    with pytest.raises(ValueError, match="no longer active"):
        _pettingzoo(strict=True).rollout(100, policy=_still, break_when_any_done=False, break_when_all_done=True)


def test_gym_env_by_id():
    """GymEnv passes frameskip=1 and retries without it on Python's 'unexpected keyword argument'."""
    env = torchrl_envs.GymEnv(ENV_ID, t_final=3.0, mode="P0")
    check_env_specs(env)
    td = env.rollout(100)
    assert len(td) == 6 and bool(td["next", "truncated"][-1])
    assert td["action"].shape == (6, 15) and td["observation"].shape == (6, 202)


def test_gym_wrapper():
    import gymnasium as gym

    env = torchrl_envs.GymWrapper(gym.make(ENV_ID, t_final=2.0))
    check_env_specs(env)
