"""SB3 ``VecEnv`` over the batched simulator: B engagements stepped as one batch.

Two layouts:

* ``layout="shared"`` (parameter sharing): each (engagement b, defender k) pair is one slot,
  slot index ``b * M + k``; observation and action spaces are a single defender's
  (:mod:`swarm_env.hvu_defense_v0`). Every slot of an engagement receives the engagement's team
  reward at every decision and is ``done`` exactly when the engagement ends, so each slot's
  return is the team's return. A defender's death (P0 destroyed, P3 dropped) does not end its
  slot's episode: the slot carries the absorbing "dead" observation (all zeros; with
  ``critic_state`` the defender's own columns are zeros and the global state and id stay) and its
  actions are ignored, but it still receives the team reward until the engagement ends. (Ending a
  slot at its death, with reward 0 afterwards, as PettingZoo's removal of a departed agent would,
  credits a defender only with the team reward while it lives: the HVU's later losses, every team
  reward here being <= 0 but for the optional shaping, are then escaped by dying, and PPO on the
  slots' returns learned to lose its defenders and the HVU: issue 28, docs/learning.md.)
* ``layout="centralised"``: one slot per engagement, the global state as observation and
  Box(-1, 1, (M * 3,)) actions (as :mod:`swarm_env.envs.gym_env`).
* ``layout="shared", critic_state=True`` (centralised training, decentralised execution, as
  MAPPO): the shared layout's slots, each observation extended by the global state and the
  defender's one-hot id (:func:`swarm_env.envs.episode.critic_observations`: the defender's own
  observation first, ``obs_dim`` columns). A policy whose actor reads only those first columns and
  whose value function reads the whole row (:class:`agents.central_critic.CentralCriticPolicy`)
  is a per-defender actor with a centralised critic, trained by SB3's PPO unchanged (the rows are
  one flat Box, so VecMonitor, VecNormalize and the rollout buffer need nothing new).

Engagements auto-reset independently (``reset()`` without a seed: the next episode of their own
stream, exactly what ``ParallelEnv.reset()`` does). An end at t_f (or ``max_cycles``) sets
``infos[i]["TimeLimit.truncated"] = True`` so SB3 bootstraps; a termination sets it False.
``seed(s)`` makes the next ``reset()`` key engagement b by ``s + b``, so the VecEnv equals B
separate ParallelEnvs reset with seeds ``s, s + 1, ...`` and fed the same actions;
``PPO(..., seed=s)`` therefore repeats exactly. Works under ``VecMonitor`` and ``VecNormalize``.

Fixed layouts (opt-in, for policies tied to one deployment such as a residual on a Bernstein
plan): ``layout_seed=s`` starts every engagement from ``initial_layout(scenario, s)`` (the P0 draws
still differ by episode); with ``attacker_layouts=[...]`` as well, the defenders are ``s``'s and
the attackers come from the listed layout seeds, engagement b taking layout
``(b + B * e) % L`` at its e-th reset (the layout set of :func:`swarm_env.layout_set`).

Requires t_final to be a multiple of ``action_repeat * dt`` (every engagement then takes the same
number of physics steps in every decision); the B = 1 environments also handle a short last
decision.

``step`` has no Python loop over engagements: one batched decision, batched observations;
only the info dicts of slots that are ``done`` are filled one by one.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from ..sim import rng
from ..sim.simulator import layout_set
from ..validation import as_real_array, check_seed
from .episode import EngagementCore, critic_observations, critic_space, make_config, policy_view, summary_dict
from .observations import defender_observations, global_state

__all__ = ["HVUDefenseVecEnv", "make_vec_env"]

_LAYOUTS = {"shared": "shared", "centralised": "centralised", "centralized": "centralised"}


class HVUDefenseVecEnv(VecEnv):
    """B engagements as an SB3 VecEnv (see the module docstring).

    Args:
        n_envs: number of engagements B.
        layout: "shared" (B * M slots) or "centralised" (B slots).
        seed: seed of the simulator until ``seed()`` is called (None: OS entropy).
        render_mode: None or "rgb_array" (``render()`` shows engagement 0).
        layout_seed: start every engagement from this seed's layout (None: each its own).
        attacker_layouts: seeds of attacker layouts faced by ``layout_seed``'s defenders.
        **kwargs: the environment keyword arguments of :func:`swarm_env.hvu_defense_v0.parallel_env`,
            except that ``compile`` is *off* by default here: a batch of B engagements already
            amortises the per-operator overhead that compiling removes (compiled, 1.2x at B = 256),
            while a cold compile costs 1-2 minutes on a 2-core CPU, more than a short training
            gains. ``compile=True`` compiles each decision of all B engagements as one function at
            the first ``step`` (``SWARM_NO_COMPILE=1`` still wins).
    """

    def __init__(self, n_envs: int = 8, layout: str = "shared", seed: int | None = None,
                 render_mode: str | None = None, layout_seed: int | None = None,
                 attacker_layouts: Sequence[int] | None = None, critic_state: bool = False, **kwargs: Any) -> None:
        if layout not in _LAYOUTS:
            raise ValueError(f"layout must be 'shared' or 'centralised', got {layout!r}")
        if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs must be a positive int, got {n_envs!r}")
        if not isinstance(critic_state, bool):
            raise ValueError(f"critic_state must be True or False, got {critic_state!r}")
        if critic_state and _LAYOUTS.get(layout) != "shared":
            raise ValueError("critic_state=True extends the shared layout's per-defender slots with the global state; "
                             "the centralised layout already observes it (use layout='shared')")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if kwargs.get("compile") is None:  # see the docstring: eager unless asked
            kwargs["compile"] = False
        self.config = make_config(**kwargs)
        sc = self.config.scenario
        if sc.n_steps % self.config.action_repeat:
            raise ValueError(
                f"t_final / dt = {sc.n_steps} physics steps is not a multiple of action_repeat = "
                f"{self.config.action_repeat}; the batched VecEnv needs every engagement to take the same "
                "number of steps per decision (change t_final or action_repeat)"
            )
        self.layout = _LAYOUTS[layout]
        self.critic_state = critic_state
        self._view = "critic" if critic_state else ("global" if self.layout == "centralised" else "defenders")
        self.scenario = sc
        self.n_engagements = n_envs
        self.n_defenders = sc.n_defenders
        self.render_mode = render_mode
        self._core = EngagementCore(self.config, batch_size=n_envs, seed=seed)
        self._fixed = self._fixed_layouts(layout_seed, attacker_layouts)
        self._layout_resets = torch.zeros(n_envs, dtype=torch.int64)
        spec = self.config.obs
        if self.layout == "shared":
            n_slots = n_envs * sc.n_defenders
            obs_space = critic_space(spec) if critic_state else spec.observation_space()
            act_space = spaces.Box(-1.0, 1.0, (3,), dtype=np.float32)
        else:
            n_slots = n_envs
            obs_space = spec.state_space()
            act_space = spaces.Box(-1.0, 1.0, (3 * sc.n_defenders,), dtype=np.float32)
        super().__init__(n_slots, obs_space, act_space)
        self._actions: np.ndarray | None = None
        self._engagement_seeds: list[int] | None = None
        self._renderer = None

    def _fixed_layouts(self, layout_seed: int | None,
                       attacker_layouts: Sequence[int] | None) -> tuple[torch.Tensor, torch.Tensor] | None:
        if layout_seed is None:
            if attacker_layouts is not None:
                raise ValueError("attacker_layouts needs a layout_seed (whose defenders face every attacker layout)")
            return None
        layout_seed = check_seed(layout_seed, "layout_seed")
        seeds = [layout_seed] if attacker_layouts is None else [check_seed(x, "attacker_layouts") for x in attacker_layouts]
        if not seeds:
            raise ValueError("attacker_layouts: give at least one layout seed")
        return layout_set(self.scenario, layout_seed, seeds, device=self.config.device, dtype=self.config.dtype)

    def _reset_core(self, seed: Sequence[int] | None = None, env_ids: torch.Tensor | None = None):
        """Reset engagements (all, or ``env_ids``), placing the fixed layouts when there are any."""
        st = self._core.reset(seed, env_ids=env_ids)
        if self._fixed is None:
            return st
        if seed is not None:  # a seeded reset repeats the layout sequence too
            self._layout_resets.zero_()
        ids = torch.arange(self.n_engagements) if env_ids is None else env_ids.cpu()
        atts, dfd = self._fixed
        pick = (ids + self.n_engagements * self._layout_resets[ids]) % atts.shape[0]
        self._layout_resets[ids] += 1
        # the core's reset set seeds, episode and decision counters; this one places the layout
        return self._core.sim.reset(env_ids=env_ids, attacker_pos=atts[pick.to(atts.device)], defender_pos=dfd)

    # -- seeding ------------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Engagement b is keyed by ``seed + b`` at the next ``reset()``; returns the slots' seeds.

        ``seed=None`` draws a base seed from the OS (never from the global numpy RNG).
        """
        seed = check_seed(seed)
        if seed is None:
            seed = rng.fresh_seed()
        self._engagement_seeds = [int(seed) + b for b in range(self.n_engagements)]
        if self.layout == "shared":
            self._seeds = [s for s in self._engagement_seeds for _ in range(self.n_defenders)]
        else:
            self._seeds = list(self._engagement_seeds)
        return self._seeds

    # -- observations -------------------------------------------------------------------------
    def _raw_obs(self, st) -> torch.Tensor:
        """Observations of the engagements of ``st`` (any sub-batch), one row per slot."""
        cond = self.config.hvu_conditional
        if self.layout == "centralised":
            return global_state(policy_view(st, cond), self.config.obs).to(torch.float32)
        if self.critic_state:
            obs = critic_observations(st, self.config.obs, cond).to(torch.float32)
        else:
            obs = defender_observations(policy_view(st, cond), self.config.obs).to(torch.float32)
        return obs.reshape(obs.shape[0] * obs.shape[1], -1)

    def _obs(self, raw: torch.Tensor | None = None) -> np.ndarray:
        st = self._core.state
        if raw is None:
            raw = self._raw_obs(st)
        if self.layout == "shared":  # absorbing "dead" observation: zeros (a critic row keeps the state and id)
            alive = self._core.active(st).reshape(-1, 1).to(raw.dtype)
            if self.critic_state:
                d = self.config.obs.obs_dim
                raw = torch.cat([raw[:, :d] * alive, raw[:, d:]], dim=1)
            else:
                raw = raw * alive
        return raw.cpu().numpy().copy()

    # -- VecEnv API ---------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        self._reset_core(self._engagement_seeds)
        self._engagement_seeds = None
        self._reset_seeds()
        self._reset_options()
        self._actions = None
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._obs()

    def step_async(self, actions: np.ndarray) -> None:
        if actions is None:
            raise ValueError(f"actions is None: give an array of shape {(self.num_envs, *self.action_space.shape)}")
        self._actions = actions

    def _check_actions(self, actions: Any) -> torch.Tensor:
        b, m = self.n_engagements, self.n_defenders
        a = as_real_array(actions, "actions")
        want = (self.num_envs, *self.action_space.shape)
        if a.shape != want:
            raise ValueError(f"actions: expected shape {want}, got {a.shape}")
        bad = ~np.isfinite(a)
        if bad.any():
            slot = int(np.flatnonzero(bad.reshape(self.num_envs, -1).any(-1))[0])
            if self.layout == "shared":
                where = f"slot {slot} (engagement {slot // m}, defender_{slot % m})"
            else:
                k = int(np.flatnonzero(bad[slot])[0]) // 3
                where = f"slot {slot} (engagement {slot}, defender_{k})"
            raise ValueError(f"actions contain NaN or infinite values at {where}")
        return torch.from_numpy(a.reshape(b, m, 3))

    def step_wait(self) -> VecEnvStepReturn:
        if not self._core.started:
            raise RuntimeError("step() before reset(): call reset() first")
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async(actions)")
        a = self._check_actions(self._actions)
        self._actions = None
        res = self._core.decide(a, view=self._view)
        ended = res.ended
        m = self.n_defenders
        final_t = res.observation.reshape(self.num_envs, -1)
        final = self._obs(final_t)  # terminal observations: a slot dead at the end shows the dead one
        if self.layout == "shared":  # the team's reward and end for every slot, the dead included (docstring)
            rewards = res.reward[:, None].expand(-1, m).to(torch.float32).reshape(-1).numpy()
            done_t = ended[:, None].expand(-1, m)
            trunc_t = done_t & res.truncated[:, None]
        else:
            rewards = res.reward.to(torch.float32).numpy()
            done_t, trunc_t = ended, res.truncated
        dones = done_t.reshape(-1).numpy().copy()
        truncs = trunc_t.reshape(-1).numpy()
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        done_idx = np.flatnonzero(dones)
        if done_idx.size:
            per = m if self.layout == "shared" else 1
            summ = res.summary.numpy()[done_idx // per]
            for j, i in enumerate(done_idx.tolist()):
                infos[i] = {
                    "terminal_observation": final[i].copy(),
                    "TimeLimit.truncated": bool(truncs[i]),
                    **summary_dict(summ[j]),
                }
        if bool(ended.any()):  # auto-reset: fresh observations of the reset engagements only
            ids = ended.nonzero().flatten()
            st = self._reset_core(env_ids=ids)
            per = m if self.layout == "shared" else 1
            slots = (ids[:, None] * per + torch.arange(per)).reshape(-1).to(final_t.device)
            final_t = final_t.index_copy(0, slots, self._raw_obs(st.index(ids)).reshape(slots.numel(), -1))
        return self._obs(final_t), rewards, dones, infos

    def close(self) -> None:
        pass

    def render(self, mode: str | None = None) -> np.ndarray | None:
        """Frame of engagement 0 (``render_mode="rgb_array"``)."""
        mode = mode or self.render_mode
        if mode != "rgb_array":
            return None
        return self.get_images()[0]

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame per engagement (not per slot)."""
        from ..viz.render import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.scenario)
        st = self._core.state
        return [self._renderer(st, b) for b in range(self.n_engagements)]

    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        fn = getattr(self, method_name)
        out = fn(*method_args, **method_kwargs)
        return [out for _ in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._indices(indices)]

    @property
    def simulator(self):
        """The underlying batched :class:`swarm_env.Simulator`."""
        return self._core.sim


def make_vec_env(n_envs: int = 8, layout: str = "shared", seed: int | None = None, **kwargs: Any) -> HVUDefenseVecEnv:
    """Shorthand for :class:`HVUDefenseVecEnv`."""
    return HVUDefenseVecEnv(n_envs=n_envs, layout=layout, seed=seed, **kwargs)
