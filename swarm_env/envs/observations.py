"""Batched observation builders shared by every face (ParallelEnv, Gymnasium env, SB3 VecEnv).

Like VMAS scenarios, every function here is batched: it takes a :class:`SimState` of B
engagements and returns a tensor with the batch first. The environments only translate.

Per-defender observation (``defender_observations``, shape (B, M, obs_dim)), all scaled to
order one and clipped to ``[-clip, clip]`` (positions by ``pos_scale``, velocities by
``vel_scale``):

==========================  =====  ===========================================================
slice                       size   content
==========================  =====  ===========================================================
``own_pos``                 3      own position minus the HVU position, / pos_scale
``own_vel``                 3      own velocity, / vel_scale
``own_q``                   1      own survival probability Q (P0: alive flag)
``hvu_q``                   1      HVU survival probability Q_0
``time_left``               1      (t_final - t) / t_final in [0, 1]
``attackers``               8 k_a  the k_a nearest living attackers, nearest first, each
                                   (relative position 3, relative velocity 3, Q, presence);
                                   padded with zeros (presence 0)
``defenders``               8 k_d  the k_d nearest other living defenders, same layout
==========================  =====  ===========================================================

Opt-in plan features (``plan_observations``, shape (B, M, 12), for policies that correct a
Bernstein plan): the plan's position and velocity offsets from the defender now and
``lookahead`` seconds ahead, (s*(t) - s, w*(t) - w, s*(t + tau) - s, w*(t + tau) - w), scaled and
clipped like the rest. They are appended by whoever holds the plan; the table above is unchanged.

"Living" means the alive flag (P0: not destroyed, P3: above the threshold; in P1 and P2 every
agent lives). The global state (``global_state``, shape (B, state_dim)) is ``hvu_q``,
``time_left``, then every attacker and every defender in index order as (position relative to
the HVU 3, velocity 3, Q, alive flag), scaled like the observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from gymnasium import spaces

from ..sim.scenario import Scenario
from ..sim.state import SimState

__all__ = ["ENTITY_FEATURES", "PLAN_FEATURES", "ObservationSpec", "defender_observations", "global_state",
           "plan_observations"]

ENTITY_FEATURES = 8
"""Features per observed entity: relative position (3), relative velocity (3), Q, presence."""

PLAN_FEATURES = 12
"""Plan features per defender: position and velocity offsets to the plan, now and a little ahead."""

_OWN = 9


@dataclass(frozen=True)
class ObservationSpec:
    """Sizes and scales of the observations (derived from a scenario in one place).

    Attributes:
        n_attackers, n_defenders: N and M.
        k_attackers, k_defenders: how many nearest attackers / other defenders each defender sees.
        pos_scale: length unit of the observation (default ``max(attacker_distance, defender_radius, 1)``).
        vel_scale: speed unit (default the attackers' terminal speed ``k_leader / damping``, at least 1).
        clip: scaled positions and velocities are clipped to ``[-clip, clip]``.
        t_final: episode length in seconds.
    """

    n_attackers: int
    n_defenders: int
    k_attackers: int = 8
    k_defenders: int = 4
    pos_scale: float = 40.0
    vel_scale: float = 1.0
    clip: float = 10.0
    t_final: float = 60.0

    def __post_init__(self) -> None:
        for name in ("k_attackers", "k_defenders"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be a non-negative int, got {v!r}")
        for name in ("pos_scale", "vel_scale", "clip", "t_final"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")

    @classmethod
    def from_scenario(cls, sc: Scenario, k_attackers: int = 8, k_defenders: int = 4, clip: float = 10.0) -> ObservationSpec:
        terminal = sc.k_leader / sc.damping if sc.damping > 0 else 0.0
        return cls(
            n_attackers=sc.n_attackers,
            n_defenders=sc.n_defenders,
            k_attackers=k_attackers,
            k_defenders=k_defenders,
            pos_scale=float(max(sc.attacker_distance, sc.defender_radius, 1.0)),
            vel_scale=float(max(terminal, 1.0)),
            clip=float(clip),
            t_final=float(sc.t_final),
        )

    # -- sizes --------------------------------------------------------------------------------
    @property
    def obs_dim(self) -> int:
        return _OWN + ENTITY_FEATURES * (self.k_attackers + self.k_defenders)

    @property
    def state_dim(self) -> int:
        return 2 + ENTITY_FEATURES * (self.n_attackers + self.n_defenders)

    def obs_slices(self) -> dict[str, slice]:
        """Named slices of the per-defender observation vector."""
        a0 = _OWN
        d0 = a0 + ENTITY_FEATURES * self.k_attackers
        return {
            "own_pos": slice(0, 3),
            "own_vel": slice(3, 6),
            "own_q": slice(6, 7),
            "hvu_q": slice(7, 8),
            "time_left": slice(8, 9),
            "attackers": slice(a0, d0),
            "defenders": slice(d0, d0 + ENTITY_FEATURES * self.k_defenders),
        }

    # -- bounds and spaces --------------------------------------------------------------------
    def _entity_bounds(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        lo = np.tile(np.array([-self.clip] * 6 + [0.0, 0.0], dtype=np.float32), n)
        hi = np.tile(np.array([self.clip] * 6 + [1.0, 1.0], dtype=np.float32), n)
        return lo, hi

    def obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        own_lo = np.array([-self.clip] * 6 + [0.0, 0.0, 0.0], dtype=np.float32)
        own_hi = np.array([self.clip] * 6 + [1.0, 1.0, 1.0], dtype=np.float32)
        e_lo, e_hi = self._entity_bounds(self.k_attackers + self.k_defenders)
        return np.concatenate([own_lo, e_lo]), np.concatenate([own_hi, e_hi])

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        e_lo, e_hi = self._entity_bounds(self.n_attackers + self.n_defenders)
        return (np.concatenate([np.zeros(2, np.float32), e_lo]), np.concatenate([np.ones(2, np.float32), e_hi]))

    def observation_space(self) -> spaces.Box:
        lo, hi = self.obs_bounds()
        return spaces.Box(lo, hi, dtype=np.float32)

    def state_space(self) -> spaces.Box:
        lo, hi = self.state_bounds()
        return spaces.Box(lo, hi, dtype=np.float32)

    def dead_observation(self) -> np.ndarray:
        """The absorbing observation of a destroyed defender (all zeros: inside the space)."""
        return np.zeros(self.obs_dim, dtype=np.float32)


def _time_left(state: SimState, spec: ObservationSpec) -> torch.Tensor:
    return ((spec.t_final - state.t) / spec.t_final).clamp(0.0, 1.0)


def _nearest(rel_pos: torch.Tensor, ent_vel: torch.Tensor, obs_vel: torch.Tensor, q: torch.Tensor,
             valid: torch.Tensor, k: int, spec: ObservationSpec) -> torch.Tensor:
    """Features of the k nearest valid entities, (B, M, k * 8).

    Args:
        rel_pos: (B, M, K, 3) entity position minus observer position.
        ent_vel: (B, K, 3) entity velocities; obs_vel: (B, M, 3) observer velocities (the relative
            velocity is formed for the k selected entities only).
        q: (B, K) entity Q; valid: (B, M, K) bool.
    """
    b, m, n_ent = rel_pos.shape[:3]
    kk = min(k, n_ent)
    if kk == 0:
        return rel_pos.new_zeros(b, m, k * ENTITY_FEATURES)
    d2 = (rel_pos * rel_pos).sum(-1).masked_fill(~valid, math.inf)
    dist, idx = torch.topk(d2, kk, dim=-1, largest=False, sorted=True)
    pres = torch.isfinite(dist).to(rel_pos.dtype)[..., None]  # (B, M, kk, 1)
    idx3 = idx[..., None].expand(b, m, kk, 3)
    c = spec.clip
    p = torch.gather(rel_pos, 2, idx3).div(spec.pos_scale).clamp(-c, c)
    v = (torch.gather(ent_vel[:, None].expand(b, m, n_ent, 3), 2, idx3) - obs_vel[:, :, None]).div(spec.vel_scale).clamp(-c, c)
    qq = torch.gather(q[:, None].expand(b, m, n_ent), 2, idx)[..., None]
    feat = torch.cat([p, v, qq, torch.ones_like(qq)], dim=-1) * pres  # absent: all zeros (presence 0)
    if kk < k:
        feat = torch.nn.functional.pad(feat, (0, 0, 0, k - kk))
    return feat.reshape(b, m, k * ENTITY_FEATURES)


def defender_observations(state: SimState, spec: ObservationSpec) -> torch.Tensor:
    """Per-defender observations (B, M, obs_dim) in the state's dtype (see the module table)."""
    dp, dv = state.defender_pos, state.defender_vel
    b, m = dp.shape[:2]
    c = spec.clip
    own_p = ((dp - state.hvu_pos[:, None, :]) / spec.pos_scale).clamp(-c, c)
    own_v = (dv / spec.vel_scale).clamp(-c, c)
    head = torch.stack([state.defender_q, state.hvu_q[:, None].expand(b, m),
                        _time_left(state, spec)[:, None].expand(b, m)], dim=-1)
    # attackers
    rel_a = state.attacker_pos[:, None, :, :] - dp[:, :, None, :]
    valid_a = state.attacker_alive[:, None, :].expand(b, m, -1)
    att = _nearest(rel_a, state.attacker_vel, dv, state.attacker_q, valid_a, spec.k_attackers, spec)
    # other defenders
    rel_d = dp[:, None, :, :] - dp[:, :, None, :]
    not_self = ~torch.eye(m, dtype=torch.bool, device=dp.device)[None]
    valid_d = state.defender_alive[:, None, :] & not_self
    dfd = _nearest(rel_d, dv, dv, state.defender_q, valid_d, spec.k_defenders, spec)
    return torch.cat([own_p, own_v, head, att, dfd], dim=-1)


def _entities(pos: torch.Tensor, vel: torch.Tensor, q: torch.Tensor, alive: torch.Tensor, hvu: torch.Tensor,
              spec: ObservationSpec) -> torch.Tensor:
    c = spec.clip
    p = ((pos - hvu[:, None, :]) / spec.pos_scale).clamp(-c, c)
    v = (vel / spec.vel_scale).clamp(-c, c)
    return torch.cat([p, v, q[..., None], alive[..., None].to(pos.dtype)], dim=-1).flatten(1)


def global_state(state: SimState, spec: ObservationSpec) -> torch.Tensor:
    """Global state (B, state_dim): HVU Q, time left, then all attackers and defenders."""
    head = torch.stack([state.hvu_q, _time_left(state, spec)], dim=-1)
    att = _entities(state.attacker_pos, state.attacker_vel, state.attacker_q, state.attacker_alive, state.hvu_pos, spec)
    dfd = _entities(state.defender_pos, state.defender_vel, state.defender_q, state.defender_alive, state.hvu_pos, spec)
    return torch.cat([head, att, dfd], dim=-1)


def plan_observations(state: SimState, spec: ObservationSpec, pos_now: torch.Tensor, vel_now: torch.Tensor,
                      pos_ahead: torch.Tensor, vel_ahead: torch.Tensor) -> torch.Tensor:
    """Plan features (B, M, PLAN_FEATURES): offsets of the planned positions / velocities (B, M, 3 each,
    now and ahead) from the defenders' own, scaled by ``pos_scale / 10`` (deviations from a plan are
    small next to the arena) / ``vel_scale`` and clipped."""
    c = spec.clip
    dp, dv = state.defender_pos, state.defender_vel
    unit = spec.pos_scale / 10.0
    return torch.cat([((pos_now - dp) / unit).clamp(-c, c), ((vel_now - dv) / spec.vel_scale).clamp(-c, c),
                      ((pos_ahead - dp) / unit).clamp(-c, c), ((vel_ahead - dv) / spec.vel_scale).clamp(-c, c)],
                     dim=-1)
