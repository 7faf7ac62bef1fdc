"""Trained Stable-Baselines3 policies as controllers of the batched simulator.

:class:`PolicyController` turns a trained model into the controller interface
(``state -> u``) so that evaluation, comparison and rendering treat it like any other
defender: it builds exactly the observations the policy was trained on (the same batched
builders as the environments, the absorbing zero observation for dead defenders, the saved
VecNormalize statistics), queries the policy deterministically once per decision and holds
the action for ``action_repeat`` physics steps.

A training run folder (``swarm train``) holds ``config.yaml`` (the training config), the
project's own files ``policy.pt`` / ``best_policy.pt`` (the policy's weights and spaces: tensors
only, read with ``torch.load(weights_only=True)``) and ``vecnormalize.npz`` /
``best_vecnormalize.npz`` (the normalisation statistics: plain arrays, read with
``allow_pickle=False``), and, for SB3 users (rl-zoo3, ``PPO.load``), ``model.zip`` /
``best_model.zip``. :meth:`PolicyController.load` takes the folder or a file inside it and
rebuilds the SB3 policy from ``config.yaml``: it never opens an SB3 zip unless told to
(``trust_sb3_zip=True``), because an SB3 zip is a third-party format whose cloudpickle payload
runs code when it is loaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from swarm_env import SimState, Simulator
from swarm_env.envs.episode import critic_observations
from swarm_env.envs.observations import ObservationSpec, defender_observations, global_state
from swarm_env.files import read_npz

from .spec import algo_class, is_run_folder, read_run_config

__all__ = ["PolicyController", "build_sb3_policy", "is_run_folder", "load_normalization", "load_policy_file",
           "read_run_config", "sb3_policy_class", "sb3_policy_kwargs"]

POLICY_FORMAT = "swarm-engage policy v1"
#: what the ``--help`` of every command taking a run folder says about SB3 zips
SB3_ZIP_NOTE = ("a `swarm train` run folder is loaded from its own policy.pt and vecnormalize.npz; an SB3 model.zip "
                "is a third-party format whose pickled payload can run code, and is never opened")
NORM_FORMAT = "swarm-engage vecnormalize v1"
_NORM_KEYS = ("obs_mean", "obs_var", "obs_count", "ret_mean", "ret_var", "ret_count", "clip_obs", "clip_reward",
              "gamma", "epsilon", "norm_obs", "norm_reward")


# -- the project's own files (no code runs when they are read) -----------------------------------
def actor_obs_dim(cfg: Any) -> int:
    """Width of a defender's own observation under ``cfg``'s observation options."""
    return ObservationSpec(1, 1, k_attackers=cfg.env.k_attackers, k_defenders=cfg.env.k_defenders).obs_dim


def sb3_policy_kwargs(cfg: Any) -> dict[str, Any]:
    """The ``policy_kwargs`` of a training config's SB3 policy (``cfg``: a TrainConfig)."""
    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[cfg.policy.activation]
    pk: dict[str, Any] = {"net_arch": list(cfg.policy.net_arch), "activation_fn": act}
    if cfg.policy.log_std_init is not None and cfg.algo == "ppo":
        pk["log_std_init"] = cfg.policy.log_std_init
    if cfg.policy.critic_policy:
        d = actor_obs_dim(cfg)
        pk.update(actor_dim=d, critic_dim=None if cfg.policy.critic == "central" else d,
                  normalize_value=cfg.policy.value_norm, value_norm_beta=cfg.policy.value_norm_beta)
    return pk


def sb3_policy_class(cfg: Any) -> Any:
    """The SB3 policy class of a training config: ``MlpPolicy`` or :class:`agents.central_critic.CentralCriticPolicy`."""
    if cfg.policy.critic_policy:
        from .central_critic import CentralCriticPolicy

        return CentralCriticPolicy
    return algo_class(cfg.algo).policy_aliases["MlpPolicy"]


def build_sb3_policy(cfg: Any, observation_space: Any, action_space: Any) -> Any:
    """The (untrained) SB3 policy a training config builds, without an algorithm or env."""
    kwargs = sb3_policy_kwargs(cfg)
    if cfg.algo != "td3":  # PPO and SAC pass use_sde to their policy
        kwargs["use_sde"] = bool(cfg.algo_kwargs.get("use_sde", False))
    return sb3_policy_class(cfg)(observation_space, action_space, lambda _: 0.0, **kwargs)


def _box(low: torch.Tensor, high: torch.Tensor) -> Any:
    from gymnasium import spaces

    return spaces.Box(low.numpy(), high.numpy(), dtype=low.numpy().dtype)


def load_policy_file(path: str | Path, cfg: Any) -> Any:
    """The SB3 policy saved in ``path`` (``policy.pt``, written by ``swarm train``), rebuilt from ``cfg``.

    Read with ``torch.load(weights_only=True)``: tensors and plain containers only, never code.
    """
    path = Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a truncated file, or one holding anything but tensors
        raise ValueError(f"{path}: not a policy file written by `swarm train` ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict) or data.get("format") != POLICY_FORMAT:
        raise ValueError(f"{path}: not a policy file written by `swarm train` (format {POLICY_FORMAT!r})")
    if data.get("algo") != cfg.algo:
        raise ValueError(f"{path}: a {data.get('algo')} policy, but config.yaml says algo={cfg.algo}")
    try:
        policy = build_sb3_policy(cfg, _box(data["observation_low"], data["observation_high"]),
                                  _box(data["action_low"], data["action_high"]))
        policy.load_state_dict(data["state_dict"])
    except (KeyError, RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: does not match the architecture of config.yaml ({str(exc).splitlines()[0]})") from None
    policy.set_training_mode(False)
    return policy


def load_normalization(path: str | Path) -> dict[str, Any]:
    """VecNormalize statistics from ``path`` (``vecnormalize.npz``, written by ``swarm train``).

    Returns ``obs_mean``, ``obs_var``, ``obs_count``, ``ret_mean``, ``ret_var``, ``ret_count`` (arrays
    / floats) and the settings ``clip_obs``, ``clip_reward``, ``gamma``, ``epsilon``, ``norm_obs``,
    ``norm_reward``. Read with ``allow_pickle=False``.
    """
    path = Path(path)
    if path.suffix == ".pkl":
        raise ValueError(f"{path}: pickled VecNormalize statistics (an older swarm-engage) are not loaded, because "
                         "unpickling runs code; retrain, or convert them yourself if you trust the file")
    data = read_npz(path, ("format", *_NORM_KEYS), "VecNormalize statistics written by `swarm train`")
    if str(data["format"]) != NORM_FORMAT:
        raise ValueError(f"{path}: not VecNormalize statistics written by `swarm train` (format {data['format']})")
    out: dict[str, Any] = {k: data[k].astype(np.float64) for k in ("obs_mean", "obs_var", "ret_mean", "ret_var")}
    for k in ("obs_count", "ret_count", "clip_obs", "clip_reward", "gamma", "epsilon"):
        out[k] = float(data[k])
    out["norm_obs"], out["norm_reward"] = bool(data["norm_obs"]), bool(data["norm_reward"])
    if not all(np.isfinite(v).all() for v in out.values()) or (out["obs_var"] < 0).any():
        raise ValueError(f"{path}: VecNormalize statistics hold NaN, infinite or negative variances")
    return out


class _RunningStats:
    """The ``mean`` / ``var`` / ``count`` of VecNormalize's RunningMeanStd, as read from a file."""

    def __init__(self, mean: np.ndarray, var: np.ndarray, count: float) -> None:
        self.mean, self.var, self.count = mean, var, count


class PolicyController:
    """A trained SB3 policy driving every defender of a batch.

    Args:
        model: a trained SB3 algorithm (PPO, SAC, TD3) or its policy: anything with SB3's
            ``predict(obs, deterministic=True)`` and ``observation_space``.
        layout: "shared" (one policy per defender observation) or "centralised" (global state).
        k_attackers, k_defenders, obs_clip: the observation options it was trained with.
        action_repeat: physics steps per decision (None: a decision every 0.5 s).
        obs_rms: VecNormalize's running mean / variance of observations (None: raw).
        clip_obs, epsilon: VecNormalize's clipping and epsilon.
        name: label in tables.
        residual: a heuristic whose action (in units of u_max) the policy's is added to (the
            sum clipped to the box), as in training with ``policy.residual``.
        critic_state: the shared layout's rows carry the global state and the defender's id
            after its own observation (a centralised-critic policy, :mod:`agents.central_critic`;
            its actor reads only the own observation).
    """

    open_loop = False

    def __init__(self, model: Any, layout: str = "shared", k_attackers: int = 8, k_defenders: int = 4,
                 obs_clip: float = 10.0, action_repeat: int | None = None, obs_rms: Any = None,
                 clip_obs: float = 10.0, epsilon: float = 1e-8, name: str = "policy",
                 residual: str | None = None, critic_state: bool = False) -> None:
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
        self.critic_state = bool(critic_state)
        self._base = None
        self._spec: ObservationSpec | None = None
        self._u: torch.Tensor | None = None
        self._every = 10
        self._u_max = 1.0

    # -- construction from a run ---------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, best: bool = True, name: str | None = None, *,
             trust_sb3_zip: bool = False) -> PolicyController:
        """Load from a run folder (or a file in one); ``best`` prefers ``best_policy.pt``.

        Only the project's own files are read (``policy.pt``, ``vecnormalize.npz``: no code runs).
        A path to ``model.zip`` / ``best_model.zip`` loads its sibling ``policy.pt`` /
        ``best_policy.pt``; the zip itself (SB3's format, whose cloudpickle payload runs code when
        loaded) is opened only with ``trust_sb3_zip=True``, for a zip from a source you trust.
        """
        p, folder, cfg = read_run_config(path)
        if p.is_file():
            tail = next((t for t in ("model.zip", "policy.pt") if p.name.endswith(t)), None)
            if tail is None:
                raise ValueError(f"{p}: give a run folder or its policy.pt / best_policy.pt (or model.zip)")
            prefix = p.name[: -len(tail)]
        else:
            prefix = "best_" if best and (folder / "best_policy.pt").exists() else ""
        policy_file, norm_file = folder / f"{prefix}policy.pt", folder / f"{prefix}vecnormalize.npz"
        if p.is_file() and p.suffix == ".zip" and trust_sb3_zip:
            try:
                model = algo_class(cfg.algo).load(str(p), device="cpu")
            except Exception as exc:  # a truncated or foreign zip
                raise ValueError(f"{p}: cannot load a {cfg.algo.upper()} model ({exc})") from exc
        elif policy_file.exists():
            model = load_policy_file(policy_file, cfg)
        else:
            zips = [z.name for z in (p, folder / f"{prefix}model.zip") if z.suffix == ".zip" and z.exists()]
            hint = (f"; {zips[0]} is an SB3 zip, a third-party format that can run code when loaded: it is opened "
                    "only with PolicyController.load(..., trust_sb3_zip=True)") if zips else ""
            raise FileNotFoundError(f"{policy_file} does not exist{hint}")
        return cls.from_model(cfg, model, norm_file, name)

    @classmethod
    def from_files(cls, cfg: Any, policy_file: str | Path, norm_file: str | Path | None = None,
                   name: str | None = None) -> PolicyController:
        """The controller of ``cfg`` (a run's PolicySpec) with the policy in ``policy_file`` (a
        ``policy.pt``) and the statistics in ``norm_file`` (needed when the run normalises observations)."""
        return cls.from_model(cfg, load_policy_file(policy_file, cfg), norm_file, name)

    @classmethod
    def from_model(cls, cfg: Any, model: Any, norm_file: str | Path | None = None,
                   name: str | None = None) -> PolicyController:
        obs_rms = None
        if cfg.normalize.obs:
            if norm_file is None or not Path(norm_file).exists():
                raise FileNotFoundError(f"{norm_file} does not exist (the run normalises observations)")
            stats = load_normalization(norm_file)
            obs_rms = _RunningStats(stats["obs_mean"], stats["obs_var"], stats["obs_count"])
        return cls(model, layout=cfg.layout, k_attackers=cfg.env.k_attackers, k_defenders=cfg.env.k_defenders,
                   obs_clip=cfg.env.obs_clip, action_repeat=cfg.env.action_repeat, obs_rms=obs_rms,
                   clip_obs=cfg.normalize.clip_obs, name=name or f"{cfg.algo} {cfg.layout}",
                   residual=cfg.policy.residual, critic_state=cfg.policy.critic_policy)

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
        if self.layout == "centralised":
            have = self._spec.state_dim
        else:
            have = self._spec.obs_dim + (self._spec.state_dim + self._spec.n_defenders if self.critic_state else 0)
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
                if self.critic_state:  # the actor reads the own-observation columns only
                    obs = critic_observations(state, self._spec).to(torch.float32)
                else:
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
