"""Projected Adam in position control points: the one optimiser loop (see :mod:`agents.optimizer`)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .objective import TrajectoryObjective

__all__ = ["AdamState", "adam_iterations", "rejection_margin"]


@dataclass
class AdamState:
    """Projected Adam's state over a batch of P problems (x has the objective's free shape)."""

    x: np.ndarray
    m: np.ndarray
    v: np.ndarray
    it: int
    best_x: np.ndarray
    best_loss: np.ndarray  # (P,)
    best_it: np.ndarray  # (P,) int
    best_info: list[dict[str, float]]
    lr_scale: np.ndarray  # (P,): halved at every rejected step
    rejected: int = 0

    @classmethod
    def start(cls, x0: np.ndarray, loss0: np.ndarray, info0: list[dict[str, float]]) -> AdamState:
        p = len(loss0)
        return cls(x0.copy(), np.zeros_like(x0), np.zeros_like(x0), 0, x0.copy(), np.asarray(loss0, float).copy(),
                   np.zeros(p, dtype=np.int64), list(info0), np.ones(p))

    def offer(self, x: np.ndarray, loss: np.ndarray, info: list[dict[str, float]], it: int, shared: bool) -> None:
        """Keep, per problem, the best iterate seen."""
        better = np.asarray(loss) < self.best_loss
        if not better.any():
            return
        if shared:
            self.best_x = x.copy()
        else:
            self.best_x[better] = x[better]
        self.best_loss = np.where(better, loss, self.best_loss)
        self.best_it = np.where(better, it, self.best_it)
        self.best_info = [i if b else o for i, o, b in zip(info, self.best_info, better)]


def _lr(lr: float, lr_final: float, it: int, total: int) -> float:
    frac = it / max(1, total - 1)
    return lr_final + 0.5 * (lr - lr_final) * (1 + math.cos(math.pi * min(1.0, frac)))


def rejection_margin(best: np.ndarray) -> np.ndarray:
    """How far above the best objective an iterate may land before its step is undone.

    1 + 5 % of |J|: Adam is not monotone and small rises are its normal noise, but J here is a
    log of hazards whose scale is |J| itself (a plan holding the swarm off has J ~ -1e4, and one
    step too far lets an attacker through: J ~ 0).
    """
    return 1.0 + 0.05 * np.abs(best)


def adam_iterations(obj: TrajectoryObjective, st: AdamState, total: int, lr: float, lr_final: float,
                    stop: Callable[[], bool] | None = None, on_iteration: Callable[[AdamState, float, dict], None] | None = None,
                    inspect: Callable[[int, np.ndarray, np.ndarray, list[dict]], None] | None = None) -> AdamState:
    """Projected Adam on ``obj`` from ``st`` until ``st.it == total`` (or ``stop()``): the one loop.

    Each iteration: J and dJ/dx of every problem by one batched rollout with autograd, Adam's
    moments (elementwise, so batched problems stay independent), a step of ``_lr`` (cosine decay
    from ``lr`` to ``lr_final`` over ``total``) in position units, the projection. The iterate is
    offered to the per-problem best before it moves; the last iterate is evaluated at the end.
    Safeguard: a problem whose iterate lands more than :func:`rejection_margin` above its best
    goes back to its best iterate with its first moment cleared and its step halved (the
    landscape of log-hazards has cliffs where an attacker slips through).
    ``inspect(it, x, losses, infos)`` sees every evaluated iterate before it moves (and the last
    one): the P0 validation of :func:`agents.optimizer.optimize_trajectories` hooks in here.
    """
    b1, b2, eps = 0.9, 0.999, 1e-12
    axes = tuple(range(-3, 0))  # a plan's axes (M, n - 1, 3): the normalisation is per problem
    while st.it < total and not (stop is not None and stop()):
        it = st.it
        losses, g, infos = obj.evaluate(st.x, grad=True)
        if not np.all(np.isfinite(losses)) or not np.all(np.isfinite(g)):
            raise FloatingPointError(f"non-finite objective or gradient at iteration {it}")
        st.offer(st.x, losses, infos, it, obj.shared)
        if inspect is not None:
            inspect(it, st.x, losses, infos)
        reject = losses > st.best_loss + rejection_margin(st.best_loss)  # (P,)
        st.m = b1 * st.m + (1 - b1) * g
        st.v = b2 * st.v + (1 - b2) * g * g
        mh, vh = st.m / (1 - b1 ** (it + 1)), st.v / (1 - b2 ** (it + 1))
        root = np.sqrt(vh)
        scale = st.lr_scale if obj.shared else st.lr_scale[:, None, None, None]
        step = _lr(lr, lr_final, it, total) * scale * mh / (root + eps * (1 + root.max(axis=axes, keepdims=True)))
        x_new = obj.projection(st.x - step)
        if reject.any():
            st.rejected += int(reject.sum())
            st.lr_scale = np.where(reject, 0.5 * st.lr_scale, st.lr_scale)
            if obj.shared:
                x_new, st.m = st.best_x.copy(), np.zeros_like(st.m)
            else:
                r = reject[:, None, None, None]
                x_new, st.m = np.where(r, st.best_x, x_new), np.where(r, 0.0, st.m)
        st.x = x_new
        st.it = it + 1
        if on_iteration is not None:
            on_iteration(st, float(losses.sum()), infos[0])
    losses, _, infos = obj.evaluate(st.x)
    st.offer(st.x, losses, infos, st.it, obj.shared)
    if inspect is not None:
        inspect(st.it, st.x, losses, infos)
    return st

