"""Closed-loop heuristic defenders: greedy pursuit with one-to-one assignment, and a screen.

Both are batched controllers (``state -> u`` of shape (B, M, 3)) built on one bounded
PD tracker: ``u = clip(kp (target - s) - kd w, +-u_max)``, critically damped for the
double integrator. They re-plan their targets every ``replan_every`` physics steps
(default: a decision every 0.5 s, like the environments).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from swarm_env import SimState, Simulator

__all__ = ["GreedyPursuit", "RandomController", "ScreenFormation", "pd_track"]


def pd_track(state: SimState, target: torch.Tensor, u_max: float, omega: float = 0.6) -> torch.Tensor:
    """Critically damped PD acceleration towards ``target`` (B, M, 3), clipped to the box bound."""
    u = omega * omega * (target - state.defender_pos) - 2.0 * omega * state.defender_vel
    return u.clamp(-u_max, u_max)


class _Replanning:
    """Shared machinery: a target per defender, recomputed every ``replan_every`` steps."""

    open_loop = False

    def __init__(self, replan_every: int | None = None, omega: float = 0.6) -> None:
        self.replan_every = replan_every
        self.omega = omega
        self._target: torch.Tensor | None = None
        self._u_max = 1.0
        self._every = 10

    def reset(self, sim: Simulator) -> None:
        self._u_max = sim.scenario.defender_max_accel
        self._every = self.replan_every or max(1, round(0.5 / sim.dt))
        self._target = None

    def _plan(self, state: SimState) -> torch.Tensor:
        raise NotImplementedError

    def __call__(self, state: SimState) -> torch.Tensor:
        k = int(state.step.max())
        if self._target is None or self._target.shape != state.defender_pos.shape or k % self._every == 0:
            self._target = self._plan(state)
        return pd_track(state, self._target, self._u_max, self.omega)


class GreedyPursuit(_Replanning):
    """Each defender pursues one threatening attacker (one-to-one, scipy's assignment solver).

    Threat = closeness to the HVU: the M living attackers nearest the HVU are the threats.
    Defenders are assigned to them minimising the total defender-threat distance
    (``scipy.optimize.linear_sum_assignment``), and each defender aims at a point ``lead``
    ahead of its attacker on the attacker's line to the HVU, so that it meets the attacker
    head-on: inside the repulsion range s0 (herding it back) and inside its own weapons range.
    Spare defenders (more defenders than living attackers) hold position near the HVU.
    """

    name = "greedy"

    def __init__(self, lead: float = 1.5, replan_every: int | None = None, omega: float = 0.6) -> None:
        super().__init__(replan_every, omega)
        self.lead = lead

    def _plan(self, state: SimState) -> torch.Tensor:
        x = state.attacker_pos.detach().cpu().double().numpy()
        alive = state.attacker_alive.cpu().numpy() & (state.attacker_q.detach().cpu().numpy() > 0)
        s = state.defender_pos.detach().cpu().double().numpy()
        d_alive = state.defender_alive.cpu().numpy()
        h = state.hvu_pos.detach().cpu().double().numpy()
        target = s.copy()
        for b in range(x.shape[0]):
            idx = np.flatnonzero(alive[b])
            dfd = np.flatnonzero(d_alive[b])
            if idx.size == 0 or dfd.size == 0:
                continue
            r_h = np.linalg.norm(x[b, idx] - h[b], axis=1)
            threats = idx[np.argsort(r_h)[: dfd.size]]
            cost = np.linalg.norm(s[b, dfd][:, None, :] - x[b, threats][None, :, :], axis=-1)
            rows, cols = linear_sum_assignment(cost)
            a = x[b, threats[cols]]
            to_h = h[b] - a
            dist = np.maximum(np.linalg.norm(to_h, axis=1, keepdims=True), 1e-9)
            target[b, dfd[rows]] = a + to_h / dist * np.minimum(self.lead, dist)
            spare = np.setdiff1d(dfd, dfd[rows])
            target[b, spare] = s[b, spare]
        return torch.as_tensor(target, dtype=state.defender_pos.dtype, device=state.defender_pos.device)


class ScreenFormation(_Replanning):
    """A wall of defenders across the line from the HVU to the swarm's centroid.

    Slots lie on a hexagonal patch in the plane perpendicular to that line, at ``distance``
    from the HVU towards the swarm, spaced ``spacing`` apart (below 2 s0 so the repulsion
    zones overlap and the swarm cannot slip between them). Defenders are assigned to slots by
    ``linear_sum_assignment``; the screen follows the centroid's bearing as it changes.
    """

    name = "screen"

    def __init__(self, distance: float = 12.0, spacing: float = 3.0, replan_every: int | None = None,
                 omega: float = 0.6) -> None:
        super().__init__(replan_every, omega)
        self.distance = distance
        self.spacing = spacing

    @staticmethod
    def _hex_slots(m: int, spacing: float) -> np.ndarray:
        pts = [(0.0, 0.0)]
        ring = 1
        while len(pts) < m:
            for k in range(6 * ring):
                ang = 2 * math.pi * k / (6 * ring)
                pts.append((ring * spacing * math.cos(ang), ring * spacing * math.sin(ang)))
            ring += 1
        return np.array(pts[:m])

    def _plan(self, state: SimState) -> torch.Tensor:
        x = state.attacker_pos.detach().cpu().double().numpy()
        w = (state.attacker_alive.cpu().numpy() & (state.attacker_q.detach().cpu().numpy() > 0)).astype(float)
        s = state.defender_pos.detach().cpu().double().numpy()
        d_alive = state.defender_alive.cpu().numpy()
        h = state.hvu_pos.detach().cpu().double().numpy()
        target = s.copy()
        for b in range(x.shape[0]):
            dfd = np.flatnonzero(d_alive[b])
            if w[b].sum() == 0 or dfd.size == 0:
                continue
            c = (x[b] * w[b, :, None]).sum(0) / w[b].sum()
            axis = c - h[b]
            r = np.linalg.norm(axis)
            if r < 1e-9:
                continue
            axis /= r
            helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
            e1 = np.cross(axis, helper)
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(axis, e1)
            uv = self._hex_slots(dfd.size, self.spacing)
            slots = h[b] + min(self.distance, 0.8 * r) * axis + uv[:, :1] * e1 + uv[:, 1:] * e2
            cost = np.linalg.norm(s[b, dfd][:, None, :] - slots[None], axis=-1)
            rows, cols = linear_sum_assignment(cost)
            target[b, dfd[rows]] = slots[cols]
        return torch.as_tensor(target, dtype=state.defender_pos.dtype, device=state.defender_pos.device)


class RandomController:
    """Uniform random accelerations in [-u_max, u_max], from its own seeded generator."""

    name = "random"
    open_loop = False

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self._gen = torch.Generator().manual_seed(seed)
        self._u_max = 1.0

    def reset(self, sim: Simulator) -> None:
        self._gen = torch.Generator().manual_seed(self.seed)
        self._u_max = float(sim.scenario.defender_max_accel)

    def __call__(self, state: SimState) -> torch.Tensor:
        shape = state.defender_pos.shape
        u = torch.rand(shape, generator=self._gen, dtype=torch.float64) * 2.0 - 1.0
        return (u * self._u_max).to(state.defender_pos.dtype)
