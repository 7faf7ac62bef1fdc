"""Trained Stable-Baselines3 policies as controllers of the batched simulator.

:class:`PolicyController` turns a trained model into the controller interface
(``state -> u``) so that evaluation, comparison and rendering treat it like any other
defender: it builds exactly the observations the policy was trained on (the same batched
builders as the environments, the absorbing zero observation for dead defenders, the saved
VecNormalize statistics), queries the policy deterministically once per decision and holds
the action for ``action_repeat`` physics steps.

A training run folder (``swarm train``) holds ``config.yaml`` (the training config),
``model.zip`` / ``best_model.zip`` and ``vecnormalize.pkl`` / ``best_vecnormalize.pkl``;
:meth:`PolicyController.load` takes the folder or a model file inside it.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from swarm_env import SimState, Simulator
from swarm_env.observations import ObservationSpec, defender_observations, global_state

__all__ = ["PolicyController", "is_run_folder"]


def is_run_folder(path: str | Path) -> bool:
    p = Path(path)
    if p.is_file():
        p = p.parent
    return (p / "config.yaml").exists() and any((p / f).exists() for f in ("model.zip", "best_model.zip"))


class PolicyController:
    """A trained SB3 policy driving every defender of a batch.

    Args:
        model: a trained SB3 algorithm (PPO, SAC, TD3).
        layout: "shared" (one policy per defender observation) or "centralised" (global state).
        k_attackers, k_defenders, obs_clip: the observation options it was trained with.
        action_repeat: physics steps per decision (None: a decision every 0.5 s).
        obs_rms: VecNormalize's running mean / variance of observations (None: raw).
        clip_obs, epsilon: VecNormalize's clipping and epsilon.
        name: label in tables.
        residual: a heuristic whose action (in units of u_max) the policy's is added to (the
            sum clipped to the box), as in training with ``policy.residual``.
    """

    open_loop = False

    def __init__(self, model: Any, layout: str = "shared", k_attackers: int = 8, k_defenders: int = 4,
                 obs_clip: float = 10.0, action_repeat: int | None = None, obs_rms: Any = None,
                 clip_obs: float = 10.0, epsilon: float = 1e-8, name: str = "policy",
                 residual: str | None = None) -> None:
        if layout not in ("shared", "centralised"):
            raise ValueError(f"layout must be 'shared' or 'centralised', got {layout!r}")
        self.model = model
        self.layout = layout
        self.k_attackers, self.k_defenders, self.obs_clip = k_attackers, k_defenders, obs_clip
        self.action_repeat = action_repeat
        self.obs_rms = obs_rms
        self.clip_obs, self.epsilon = clip_obs, epsilon
        self.name = name
        self.residual = residual
        self._base = None
        self._spec: ObservationSpec | None = None
        self._u: torch.Tensor | None = None
        self._every = 10
        self._u_max = 1.0

    # -- construction from a run ---------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, best: bool = True, name: str | None = None) -> PolicyController:
        """Load from a run folder (or a model file in one); ``best`` prefers ``best_model.zip``."""
        from train.config import TrainConfig, algo_class

        p = Path(path)
        folder = p.parent if p.is_file() else p
        if not (folder / "config.yaml").exists():
            raise FileNotFoundError(f"{folder}: no config.yaml (not a `swarm train` run folder)")
        raw = yaml.safe_load((folder / "config.yaml").read_text())
        cfg = TrainConfig(**raw.get("train", raw))
        if p.is_file():
            model_file = p
            stem = p.stem.removesuffix("model").removesuffix("_")
            norm_file = folder / (f"{stem}_vecnormalize.pkl" if stem else "vecnormalize.pkl")
        else:
            prefix = "best_" if best and (folder / "best_model.zip").exists() else ""
            model_file = folder / f"{prefix}model.zip"
            norm_file = folder / f"{prefix}vecnormalize.pkl"
        if not model_file.exists():
            raise FileNotFoundError(f"{model_file} does not exist")
        try:
            model = algo_class(cfg.algo).load(str(model_file), device="cpu")
        except Exception as exc:  # a truncated or foreign zip
            raise ValueError(f"{model_file}: cannot load a {cfg.algo.upper()} model ({exc})") from exc
        obs_rms = None
        if cfg.normalize.obs and norm_file.exists():
            try:
                with open(norm_file, "rb") as fh:
                    obs_rms = pickle.load(fh).obs_rms
            except Exception as exc:
                raise ValueError(f"{norm_file}: corrupt VecNormalize statistics ({exc})") from exc
        return cls(model, layout=cfg.layout, k_attackers=cfg.env.k_attackers, k_defenders=cfg.env.k_defenders,
                   obs_clip=cfg.env.obs_clip, action_repeat=cfg.env.action_repeat, obs_rms=obs_rms,
                   clip_obs=cfg.normalize.clip_obs, name=name or f"{cfg.algo} {cfg.layout}",
                   residual=cfg.policy.residual)

    # -- controller interface ------------------------------------------------------------------
    def reset(self, sim: Simulator) -> None:
        sc = sim.scenario
        self._spec = ObservationSpec.from_scenario(sc, self.k_attackers, self.k_defenders, self.obs_clip)
        self._every = self.action_repeat or max(1, round(0.5 / sim.dt))
        self._u_max = sc.defender_max_accel
        self._u = None
        if self.residual:
            from agents import resolve_controller

            self._base = resolve_controller(self.residual, sc)
            if hasattr(self._base, "reset"):
                self._base.reset(sim)
        want = self.model.observation_space.shape[0]
        have = self._spec.obs_dim if self.layout == "shared" else self._spec.state_dim
        if want != have:
            raise ValueError(
                f"policy {self.name!r} expects observations of size {want} but scenario {sc.name!r} "
                f"(N={sc.n_attackers}, M={sc.n_defenders}) gives {have}: evaluate it on the scenario it was trained on"
            )

    def _normalise(self, obs: np.ndarray) -> np.ndarray:
        if self.obs_rms is None:
            return obs
        return np.clip((obs - self.obs_rms.mean) / np.sqrt(self.obs_rms.var + self.epsilon),
                       -self.clip_obs, self.clip_obs).astype(np.float32)

    def __call__(self, state: SimState) -> torch.Tensor:
        if self._spec is None:
            raise RuntimeError("PolicyController.reset(sim) must be called before use")
        k = int(state.step.max())
        if self._u is None or k % self._every == 0 or self._u.shape != state.defender_pos.shape:
            b, m = state.defender_pos.shape[:2]
            if self.layout == "shared":
                obs = defender_observations(state, self._spec).to(torch.float32)
                obs = obs * state.defender_alive[..., None].to(obs.dtype)  # the absorbing dead observation
                obs = obs.reshape(b * m, -1).cpu().numpy()
            else:
                obs = global_state(state, self._spec).to(torch.float32).cpu().numpy()
            act, _ = self.model.predict(self._normalise(obs), deterministic=True)
            a = torch.as_tensor(np.asarray(act, dtype=np.float64).reshape(b, m, 3), dtype=state.defender_pos.dtype)
            a = a.clamp(-1.0, 1.0)
            if self._base is not None:
                a = (a + self._base(state).to(a.dtype) / self._u_max).clamp(-1.0, 1.0)
            self._u = a * self._u_max
        return self._u
