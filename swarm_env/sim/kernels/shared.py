"""What every pair back-end returns, and the chunk loop they share (public names only).

An evaluation of one configuration (positions, force weights c, shooter weights e at one time)
is an :class:`Evaluation`; every back-end of :mod:`swarm_env.sim.kernels` returns one, and
:func:`in_chunks` runs a back-end over engagement chunks.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["Evaluation", "in_chunks"]


@dataclass(frozen=True)
class Evaluation:
    """Everything one configuration (positions, weights, alive flags at one time) determines.

    Attributes:
        force: (B, N, 3) position-dependent attacker acceleration F (cohesion + defender
            repulsion + leader pull), before damping and saturation.
        log_att: (B, N) sum_k log(1 - d_att_ik e_k dt): log of each attacker's survival factor.
        log_def: (B, M) sum_i log(1 - d_def_ki e_i dt).
        log_hvu: (B,) sum_i log(1 - d_hvu_i e_i dt).
    """

    force: torch.Tensor
    log_att: torch.Tensor
    log_def: torch.Tensor
    log_hvu: torch.Tensor


def in_chunks(fn, step: int, *batched: torch.Tensor) -> Evaluation:
    """``fn(k, *chunk)`` on engagement chunks of ``step`` (k = chunk index; -1: the whole batch), concatenated."""
    b = batched[0].shape[0]
    if b <= step:
        return fn(-1, *batched)
    parts = [fn(k, *(t[i : i + step] for t in batched)) for k, i in enumerate(range(0, b, step))]
    return Evaluation(*(torch.cat(t) for t in zip(*((e.force, e.log_att, e.log_def, e.log_hvu) for e in parts))))
