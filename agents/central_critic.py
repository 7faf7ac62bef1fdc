"""A per-defender actor with a centralised critic for Stable-Baselines3's PPO (MAPPO's layout).

MAPPO (Yu et al., "The Surprising Effectiveness of PPO in Cooperative Multi-Agent Games", NeurIPS
2022) made PPO competitive in cooperative multi-agent problems with decentralised actors, a value
function on the global state, value normalisation and small clip / epoch settings. Here:

* The environment is the shared layout of :class:`swarm_env.envs.vec_env.HVUDefenseVecEnv` with
  ``critic_state=True``: one slot per (engagement, defender), whose observation row is the
  defender's own observation (``actor_dim`` columns), then the global state and the defender's
  one-hot id (:func:`swarm_env.envs.episode.critic_observations`).
* :class:`CentralCriticPolicy` is an ``ActorCriticPolicy`` whose actor network reads only the
  first ``actor_dim`` columns (so the deployed policy is decentralised: its action never depends on
  the rest, tested) and whose value network reads the whole row (``critic_dim=None``) or, for the
  per-defender critic of a controlled comparison, the same first columns (``critic_dim=actor_dim``).
* Value normalisation (``normalize_value=True``): the value head predicts the return in units of
  running statistics of the returns (:class:`ValueNorm`, an exponential moving average with
  debiasing, as MAPPO's); its output is de-normalised for SB3 (GAE, explained variance), and its
  gradient is that of the loss on the normalised target (a straight-through scaling, below). When
  the statistics move, the head's last layer is rescaled so its de-normalised output is unchanged
  (PopArt's "preserving outputs precisely", van Hasselt et al. 2016).

Why one flat Box and not a Dict observation: SB3's PPO, its rollout buffer, ``VecMonitor`` and
``VecNormalize`` take a flat Box unchanged, and SB3's ``ActorCriticPolicy`` already separates the
actor's and the critic's latent networks (``mlp_extractor.forward_actor`` / ``forward_critic``), so
the whole change is which columns each reads: PPO itself is not modified, and the saved
``policy.pt`` (a plain state dict) rebuilds it. A Dict observation would need ``MultiInputPolicy``
and a dict-aware normalisation and evaluation path for the same effect.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy
from torch import nn

__all__ = ["CentralCriticPolicy", "SplitExtractor", "ValueNorm"]


def _mlp(in_dim: int, arch: list[int], activation: type[nn.Module]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    last = in_dim
    for width in arch:
        layers += [nn.Linear(last, width), activation()]
        last = width
    return nn.Sequential(*layers), last


class SplitExtractor(nn.Module):
    """The latent networks: the actor's reads columns ``[:actor_dim]``, the critic's ``[:critic_dim]``
    (``None``: every column). The interface of SB3's ``MlpExtractor``."""

    def __init__(self, feature_dim: int, actor_dim: int, critic_dim: int | None, net_arch: Any,
                 activation_fn: type[nn.Module]) -> None:
        super().__init__()
        if isinstance(net_arch, dict):
            pi_arch, vf_arch = list(net_arch.get("pi", [])), list(net_arch.get("vf", []))
        else:
            pi_arch = vf_arch = list(net_arch)
        if not 0 < actor_dim <= feature_dim:
            raise ValueError(f"actor_dim must be in 1..{feature_dim} (the observation's width), got {actor_dim}")
        if critic_dim is not None and not 0 < critic_dim <= feature_dim:
            raise ValueError(f"critic_dim must be None or in 1..{feature_dim}, got {critic_dim}")
        self.actor_dim = actor_dim
        self.critic_dim = feature_dim if critic_dim is None else critic_dim
        self.policy_net, self.latent_dim_pi = _mlp(actor_dim, pi_arch, activation_fn)
        self.value_net, self.latent_dim_vf = _mlp(self.critic_dim, vf_arch, activation_fn)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: torch.Tensor) -> torch.Tensor:
        return self.policy_net(features[..., : self.actor_dim])

    def forward_critic(self, features: torch.Tensor) -> torch.Tensor:
        return self.value_net(features[..., : self.critic_dim])


class ValueNorm(nn.Module):
    """The value head in units of running return statistics (see the module docstring).

    ``forward`` returns the de-normalised value ``mean + std * head``; under autograd its gradient
    with respect to ``head`` is scaled by ``1 / std`` instead of ``std``, so SB3's loss
    ``(R - V)^2`` back-propagates exactly the gradient of ``((R - mean) / std - head)^2``.
    Statistics are buffers (saved in the state dict): ``mean``, ``mean_sq`` (debiased EMAs with
    weight ``beta`` per update) and ``debias``.
    """

    def __init__(self, head: nn.Linear, enabled: bool = True, beta: float = 0.95, epsilon: float = 1e-5) -> None:
        super().__init__()
        if not 0.0 <= beta < 1.0:
            raise ValueError(f"value normalisation beta must be in [0, 1), got {beta!r}")
        self.head = head
        self.enabled = enabled
        self.beta, self.epsilon = float(beta), float(epsilon)
        self.register_buffer("running_mean", torch.zeros(()))
        self.register_buffer("running_mean_sq", torch.zeros(()))
        self.register_buffer("debias", torch.zeros(()))

    def stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, std) of the returns (0, 1 before the first update)."""
        if float(self.debias) <= 0.0:
            one = torch.ones((), dtype=self.running_mean.dtype, device=self.running_mean.device)
            return one * 0.0, one
        mean = self.running_mean / self.debias
        var = (self.running_mean_sq / self.debias - mean * mean).clamp(min=self.epsilon ** 2)
        return mean, var.sqrt().clamp(min=1e-3)

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        h = self.head(latent)
        if not self.enabled:
            return h
        mean, std = self.stats()
        if not torch.is_grad_enabled():
            return mean + std * h
        hd = h.detach()
        return mean + std * hd + (h - hd) / std

    @torch.no_grad()
    def update(self, returns: np.ndarray | torch.Tensor) -> None:
        """Fold a batch of returns into the statistics, rescaling the head so its output is unchanged."""
        if not self.enabled:
            return
        x = torch.as_tensor(np.asarray(returns, dtype=np.float64)).flatten()
        if x.numel() == 0 or not bool(torch.isfinite(x).all()):
            raise ValueError("value normalisation: the returns are empty or hold NaN / infinite values")
        old_mean, old_std = self.stats()
        b = self.beta
        dev, dt = self.running_mean.device, self.running_mean.dtype
        self.running_mean.mul_(b).add_((1 - b) * x.mean().to(dev, dt))
        self.running_mean_sq.mul_(b).add_((1 - b) * (x * x).mean().to(dev, dt))
        self.debias.mul_(b).add_(1 - b)
        new_mean, new_std = self.stats()
        w, bias = self.head.weight, self.head.bias
        w.mul_(old_std / new_std)
        bias.copy_((old_std * bias + old_mean - new_mean) / new_std)


class CentralCriticPolicy(ActorCriticPolicy):
    """SB3 actor-critic policy: decentralised actor on ``[:actor_dim]``, critic on ``[:critic_dim]``
    (None: the whole row: a centralised critic), optional value normalisation (module docstring).

    Extra keyword arguments (``policy_kwargs`` of PPO): ``actor_dim`` (int, required),
    ``critic_dim`` (int or None), ``normalize_value`` (bool, default True), ``value_norm_beta``.
    """

    def __init__(self, observation_space, action_space, lr_schedule, *args, actor_dim: int, critic_dim: int | None = None,
                 normalize_value: bool = True, value_norm_beta: float = 0.95, **kwargs) -> None:
        if kwargs.get("share_features_extractor") is False:
            raise ValueError("CentralCriticPolicy splits the columns in its latent networks; keep "
                             "share_features_extractor=True (the features extractor is a flatten)")
        self.actor_dim, self.critic_dim = int(actor_dim), None if critic_dim is None else int(critic_dim)
        self.normalize_value, self.value_norm_beta = bool(normalize_value), float(value_norm_beta)
        super().__init__(observation_space, action_space, lr_schedule, *args, **kwargs)

    def _build_mlp_extractor(self) -> None:
        self.mlp_extractor = SplitExtractor(self.features_dim, self.actor_dim, self.critic_dim, self.net_arch,
                                            self.activation_fn).to(self.device)

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        # wrap the (initialised) value head; its parameters are the optimiser's already
        self.value_net = ValueNorm(self.value_net, self.normalize_value, self.value_norm_beta).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(actor_dim=self.actor_dim, critic_dim=self.critic_dim, normalize_value=self.normalize_value,
                    value_norm_beta=self.value_norm_beta)
        return data
