"""The batched state of B engagements (:class:`SimState`) and a recorded history (:class:`Rollout`).

Frozen dataclasses of tensors, batch first (gymnax's ``EnvState``): the physics
(:mod:`swarm_env.sim.physics`) maps a state to the next one, the
:class:`~swarm_env.sim.simulator.Simulator` holds the current one.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

__all__ = ["Rollout", "SimState"]


@dataclass(frozen=True)
class SimState:
    """Batched state of B engagements at one time (all tensors, batch first).

    In P0 the ``*_q`` are the alive flags as floats; in P3 ``*_alive`` is the threshold
    indicator; in P1 and P2 every ``*_alive`` stays true. ``hvu_log_q`` is log Q_0 accumulated
    from its factors (it does not underflow where Q_0 does). In P0 it is the sum of the HVU's
    per-step log survival factors along the realised path (whether or not the HVU is still
    alive): the log of its conditional survival given everything else, whose exponential is the
    Rao-Blackwellised estimate of the HVU's survival (:mod:`swarm_env.sim.stats`).
    """

    t: torch.Tensor  # (B,)
    step: torch.Tensor  # (B,) int64 physics steps since reset
    attacker_pos: torch.Tensor  # (B, N, 3)
    attacker_vel: torch.Tensor
    attacker_q: torch.Tensor  # (B, N)
    attacker_alive: torch.Tensor  # (B, N) bool
    defender_pos: torch.Tensor  # (B, M, 3)
    defender_vel: torch.Tensor
    defender_q: torch.Tensor  # (B, M)
    defender_alive: torch.Tensor
    hvu_pos: torch.Tensor  # (B, 3)
    hvu_q: torch.Tensor  # (B,)
    hvu_alive: torch.Tensor  # (B,)
    hvu_log_q: torch.Tensor  # (B,)

    def detach(self) -> SimState:
        return SimState(**{f.name: getattr(self, f.name).detach() for f in fields(self)})

    def index(self, ids: torch.Tensor | slice | int) -> SimState:
        """The sub-batch ``ids`` (kept batched)."""
        if isinstance(ids, int):
            ids = slice(ids, ids + 1)
        return SimState(**{f.name: getattr(self, f.name)[ids] for f in fields(self)})


@dataclass(frozen=True)
class Rollout:
    """Recorded history, time major: index 0 is the state the rollout started from.

    Attributes:
        t: (T+1,) times of engagement 0 (all engagements share the grid in a rollout).
        hvu_q: (T+1, B); attacker_q: (T+1, B, N); defender_q: (T+1, B, M).
        hvu_log_q: (T+1, B) accumulated log Q_0 (differentiable; the hazard is its negative).
        attacker_pos, defender_pos: (T+1, B, N|M, 3) when recorded, else None.
        final: the state at the end.
        hvu_log_hazard: (T+1, B) log of the HVU's accumulated hazard -log Q_0(t), computed in log
            space for every distance (:func:`swarm_env.sim.kernels.log_hazards`; finite and with a
            gradient where Q_0 is 1 to the last bit), when asked with ``log_hazard=True``, else None.
        attacker_log_hazard: (B, N) log of each attacker's accumulated hazard -log Q^A_i at the
            end, likewise.
    """

    t: torch.Tensor
    hvu_q: torch.Tensor
    attacker_q: torch.Tensor
    defender_q: torch.Tensor
    hvu_log_q: torch.Tensor
    attacker_pos: torch.Tensor | None
    defender_pos: torch.Tensor | None
    final: SimState
    hvu_log_hazard: torch.Tensor | None = None
    attacker_log_hazard: torch.Tensor | None = None

