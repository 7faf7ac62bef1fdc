"""Feasible initial guesses on the swarm's predictable approach path (MODEL.md, "Known difficulty")."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from swarm_env import Scenario

from ..bernstein import difference_matrix, rest_to_rest
from .objective import TrajectoryObjective

__all__ = ["best_guess", "fit_move", "heuristic_guesses"]


def fit_move(start: np.ndarray, end: np.ndarray, order: int, t_final: float, u_max: float,
             arrive: int | None = None, v_max: float | None = None) -> np.ndarray:
    """Rest-to-rest control points (M, n + 1, 3) towards ``end``, shortened until feasible.

    The acceleration control points of :func:`rest_to_rest` are linear in the displacement, so
    the displacement of each defender is scaled by min(1, 0.98 u_max / max |A|) (and likewise for
    the speed cap): the move goes as far towards the target as the bound allows.
    """
    start = np.asarray(start, dtype=np.float64)
    end = np.asarray(end, dtype=np.float64)
    c = rest_to_rest(start, end, order, arrive)
    acc = np.abs(np.einsum("ij,mjc->mic", difference_matrix(order, 2, t_final), c)).max(axis=(1, 2))
    scale = np.minimum(1.0, 0.98 * u_max / np.maximum(acc, 1e-300))
    if v_max is not None:
        vel = np.abs(np.einsum("ij,mjc->mic", difference_matrix(order, 1, t_final), c)).max(axis=(1, 2))
        scale = np.minimum(scale, 0.98 * v_max / math.sqrt(3.0) / np.maximum(vel, 1e-300))
    return rest_to_rest(start, start + scale[:, None] * (end - start), order, arrive)


def heuristic_guesses(scenario: Scenario, defender_pos: np.ndarray, order: int) -> list[tuple[str, np.ndarray]]:
    """Feasible rest-to-rest candidates (name, control points (M, n + 1, 3)) on the swarm's path.

    Without defenders the swarm heads straight for the HVU along ``attacker_direction`` at about
    K / b, so it is predictable: candidates are walls across that axis at several distances
    (each defender keeps a scaled copy of its lateral offset) and shells around the HVU (each
    defender moves radially), arriving early (about n/2 of t_f) or late.
    """
    sc = scenario
    h = np.asarray(sc.hvu_pos, dtype=np.float64)
    axis = np.asarray(sc.attacker_direction, dtype=np.float64)
    axis /= np.linalg.norm(axis)
    p = np.asarray(defender_pos, dtype=np.float64)
    rel = p - h
    along = rel @ axis
    lateral = rel - along[:, None] * axis
    dirs = rel / np.maximum(np.linalg.norm(rel, axis=1, keepdims=True), 1e-9)
    out: list[tuple[str, np.ndarray]] = []
    fit = lambda end, arrive: fit_move(p, end, order, sc.t_final, sc.defender_max_accel, arrive,  # noqa: E731
                                       sc.defender_max_speed)
    for arrive in (max(3, order // 2), order):
        for d in (6.0, 10.0, 16.0, 22.0):
            for f in (0.5, 0.8):
                out.append((f"wall d={d:g} lateral={f:g} arrive={arrive}", fit(h + d * axis + f * lateral, arrive)))
        for r in (2.0, 3.0, 4.5):
            out.append((f"shell r={r:g} arrive={arrive}", fit(h + r * dirs, arrive)))
    return out


def best_guess(obj: TrajectoryObjective, say: Callable[[str], None] | None = None) -> tuple[np.ndarray, list[str]]:
    """Each problem's best heuristic plan (:func:`heuristic_guesses`), by one batched rollout per guess.

    Returns the projected free control points (the objective's free shape) and each problem's
    guess name. The guesses are rest-to-rest moves from t = 0.
    """
    if obj.start_step != 0:
        raise ValueError("heuristic guesses are plans from t = 0")
    pos = obj.fixed[..., 0, :]  # (M, 3) shared, (B, M, 3) per engagement
    per = [pos] if obj.shared else list(pos)
    same = all(np.array_equal(p, per[0]) for p in per)
    lists = [heuristic_guesses(obj.scenario, p, obj.order) for p in (per[:1] if same else per)]
    names = [name for name, _ in lists[0]]
    best_j = np.full(obj.n_problems, np.inf)
    best_x = np.zeros(obj.free_shape)
    labels = [""] * obj.n_problems
    for i, name in enumerate(names):
        c = lists[0][i][1] if (obj.shared or same) else np.stack([gl[i][1] for gl in lists])
        x = obj.projection(np.broadcast_to(c[..., 2:, :], obj.free_shape).copy())
        j, _, _ = obj.evaluate(x)
        if say is not None:
            say(f"  guess {name}: J = {float(j.mean()):.6g}")
        better = j < best_j
        best_j = np.where(better, j, best_j)
        if obj.shared:
            best_x = x.copy() if better[0] else best_x
        else:
            best_x = np.where(better[:, None, None, None], x, best_x)
        labels = [name if b else lab for lab, b in zip(labels, better)]
    return best_x, labels
