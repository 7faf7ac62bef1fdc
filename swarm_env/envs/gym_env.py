"""Centralised Gymnasium environment: one controller for all M defenders.

=====================  =================================================================
Registered id          ``gymnasium.make("swarm_env/HVUDefense-v0")`` (importing ``swarm_env`` registers it)
Action space           Box(-1, 1, (M * 3,), float32): defender k's normalised acceleration is
                       ``action[3k : 3k + 3]``, times u_max; out-of-bound values are clipped
Observation space      Box, (2 + 8 * (N + M),) float32: the global state of
                       :func:`swarm_env.envs.observations.global_state`
Reward                 the team reward of :mod:`swarm_env.hvu_defense_v0` (Python float)
=====================  =================================================================

Same keyword arguments as :func:`swarm_env.hvu_defense_v0.parallel_env` (but ``strict``: there are
no per-agent actions to reject); an unknown one raises ``TypeError`` in Python's wording ("got an
unexpected keyword argument 'frameskip'", on which TorchRL's ``GymEnv`` retries without it).
``metadata["render_fps"]`` is the decision rate. As there, each decision is compiled by default
(``compile=None``; ``compile=False`` or ``SWARM_NO_COMPILE=1`` runs eagerly) and the first ``step``
never waits for the compiler: it steps eagerly until the configuration's package, built in a
background process the first time (or ahead by ``swarm warmup``), is in the cache, then runs it;
``gymnasium.make_vec`` (one env per copy) shares the package within a process. ``terminated`` follows
the whole-engagement rules (P0: HVU or every attacker destroyed; P3: every attacker dropped);
``truncated`` is t_f (or ``max_cycles`` decisions). Actions of destroyed or dropped defenders
are ignored. ``info`` carries ``hvu_q`` and the survivors.
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from ..validation import as_real_array, check_options, check_seed
from ..viz.render import EnvRendering
from .episode import DECISION_SECONDS, summary_dict, survivors
from .observations import global_state

__all__ = ["HVUDefenseGymEnv"]


class HVUDefenseGymEnv(EnvRendering, gym.Env):
    """One centralised agent controlling every defender (see the module docstring)."""

    # render_fps: the default decision rate; an instance sets its own (1 / (action_repeat * dt))
    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["human", "rgb_array"], "render_fps": round(1 / DECISION_SECONDS)}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        self._init_single(render_mode, kwargs)
        m = self.scenario.n_defenders
        self.observation_space = self.config.obs.state_space()
        self.action_space = spaces.Box(-1.0, 1.0, (m * 3,), dtype=np.float32)
        self._over = False

    def _obs(self) -> np.ndarray:
        return global_state(self._core.state, self.config.obs)[0].to(torch.float32).cpu().numpy().copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """``seed`` reseeds the engagement (layout, P0 draws); ``options`` is not used."""
        seed, _ = check_seed(seed), check_options(options)
        super().reset(seed=seed)
        self._core.reset(None if seed is None else [int(seed)])
        self._over = False
        if self.render_mode == "human":
            self.render()
        return self._obs(), survivors(self._core.state)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        if not self._core.started:
            raise RuntimeError("step() before reset(): call reset() first")
        if self._over:
            raise RuntimeError("step() after the episode ended: call reset() to start a new one")
        m = self.scenario.n_defenders
        a = as_real_array(action, "action")
        if a.shape != (m * 3,):
            raise ValueError(f"action: expected shape ({m * 3},) (M * 3), got {a.shape}")
        bad = ~np.isfinite(a)
        if bad.any():
            k = int(np.flatnonzero(bad)[0]) // 3
            raise ValueError(f"action contains NaN or infinite values (defender_{k})")
        res = self._core.decide(torch.from_numpy(a.reshape(1, m, 3)), view="global")
        terminated, truncated = bool(res.terminated[0]), bool(res.truncated[0])
        self._over = terminated or truncated
        if self.render_mode == "human":
            self.render()
        obs = res.observation[0].cpu().numpy().copy()
        return obs, float(res.reward[0]), terminated, truncated, summary_dict(res.summary[0].tolist())

    def _warn(self, msg: str) -> None:
        gym.logger.warn(msg)

    @property
    def simulator(self):
        return self._core.sim
