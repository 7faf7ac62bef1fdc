"""Bernstein polynomials on [0, t_f] and open-loop defender trajectories built from them.

A defender's position is ``s(t) = sum_j C_j b_{j,n}(t / t_f)`` with the Bernstein basis
``b_{j,n}(tau) = binom(n, j) tau^j (1 - tau)^(n - j)`` (MODEL.md, "Open-loop defender
trajectories"). Properties used throughout:

* partition of unity and non-negativity: ``s(t)`` lies in the convex hull of the C_j;
* end points: ``s(0) = C_0``, ``s(t_f) = C_n``; ``s'(0) = n / t_f (C_1 - C_0)``;
* the k-th derivative is again a Bernstein polynomial, of order n - k, whose control points are
  the k-th forward differences of C scaled by ``n! / (n - k)! / t_f^k``. Bounding the
  acceleration control points by u_max therefore bounds u(t) for *all* t (convex hull).

The basis is evaluated with the de Casteljau-type recursion
``b_{j,n} = (1 - tau) b_{j,n-1} + tau b_{j-1,n-1}`` (only sums of non-negative terms, no large
binomials), which is accurate to rounding for any order used here (tested to order 30).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "BernsteinTrajectory",
    "basis",
    "basis_derivative",
    "difference_matrix",
    "elevate",
    "rest_to_rest",
    "subdivide",
]


def basis(n: int, tau: np.ndarray | float) -> np.ndarray:
    """Bernstein basis of order ``n`` at ``tau`` in [0, 1]: array (len(tau), n + 1), float64."""
    if n < 0:
        raise ValueError(f"order n must be >= 0, got {n}")
    t = np.atleast_1d(np.asarray(tau, dtype=np.float64))
    b = np.zeros((t.size, n + 1))
    b[:, 0] = 1.0
    s = 1.0 - t
    for k in range(1, n + 1):
        # b_{j,k} = (1 - t) b_{j,k-1} + t b_{j-1,k-1}, right to left so b_{j-1,k-1} is still old
        b[:, k] = t * b[:, k - 1]
        for j in range(k - 1, 0, -1):
            b[:, j] = s * b[:, j] + t * b[:, j - 1]
        b[:, 0] = s * b[:, 0]
    return b


def difference_matrix(n: int, k: int, t_final: float = 1.0) -> np.ndarray:
    """(n - k + 1, n + 1) matrix mapping control points of order n to those of the k-th derivative.

    Row j is ``n! / (n - k)! / t_f^k`` times the k-th forward difference at j.
    """
    if not 0 <= k <= n:
        raise ValueError(f"derivative order k must lie in [0, n={n}], got {k}")
    d = np.eye(n + 1)
    for _ in range(k):
        d = d[1:] - d[:-1]
    return d * (math.perm(n, k) / t_final**k)


def basis_derivative(n: int, tau: np.ndarray | float, k: int, t_final: float = 1.0) -> np.ndarray:
    """Matrix (len(tau), n + 1) whose product with C gives the k-th time derivative at t = tau t_f."""
    if k > n:
        return np.zeros((np.atleast_1d(tau).size, n + 1))
    return basis(n - k, tau) @ difference_matrix(n, k, t_final)


def elevate(c: np.ndarray | torch.Tensor, times: int = 1, axis: int = -2):
    """Degree elevation: the same polynomial with order n + ``times`` (control points along ``axis``)."""
    is_t = isinstance(c, torch.Tensor)
    x = c.detach().cpu().numpy() if is_t else np.asarray(c, dtype=np.float64)
    x = np.moveaxis(x, axis, 0)
    for _ in range(times):
        n = x.shape[0] - 1
        j = np.arange(n + 2).reshape((-1,) + (1,) * (x.ndim - 1)) / (n + 1)
        pad = np.zeros((1, *x.shape[1:]))
        prev = np.concatenate([pad, x])  # C_{j-1}
        cur = np.concatenate([x, pad])  # C_j
        x = j * prev + (1 - j) * cur
    x = np.moveaxis(x, 0, axis)
    return torch.as_tensor(x, dtype=c.dtype, device=c.device) if is_t else x


def subdivide(c: np.ndarray, tau: float, axis: int = -2) -> np.ndarray:
    """Control points of the same polynomial on [tau, 1], re-parametrised to [0, 1] (de Casteljau).

    ``c`` holds the control points along ``axis``; the result has the same shape. The curve is
    unchanged: s_new(u) = s(tau + u (1 - tau)). Used to shift a plan in time (re-planning warm
    starts from the rest of the previous plan).
    """
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"tau must lie in [0, 1], got {tau}")
    x = np.moveaxis(np.asarray(c, dtype=np.float64), axis, 0)
    n = x.shape[0] - 1
    out = np.empty_like(x)
    level = x
    out[n] = x[n]
    for r in range(1, n + 1):  # level r has n - r + 1 points; its last is R_{n-r}
        level = (1.0 - tau) * level[:-1] + tau * level[1:]
        out[n - r] = level[-1]
    return np.moveaxis(out, 0, axis)


def rest_to_rest(start: np.ndarray, end: np.ndarray, n: int, arrive: int | None = None) -> np.ndarray:
    """Control points (..., n + 1, 3) of a rest-to-rest move from ``start`` to ``end``.

    ``C_0 = C_1 = start`` and ``C_j = end`` for j >= ``arrive - 1`` (default n - 1), linear in
    between: zero velocity at both ends of the move, constant velocity control points in the
    middle; the acceleration control points are non-zero only at the two corners, so scaling the
    displacement scales the peak acceleration linearly (see :func:`agents.optimizer.fit_move`).
    """
    start = np.asarray(start, dtype=np.float64)
    end = np.asarray(end, dtype=np.float64)
    arrive = n if arrive is None else int(arrive)
    if not 3 <= arrive <= n:
        raise ValueError(f"arrive must lie in [3, n={n}], got {arrive}")
    j = np.arange(n + 1)
    ramp = np.clip((j - 1) / (arrive - 2), 0.0, 1.0)  # 0 at j <= 1, 1 at j >= arrive - 1
    return start[..., None, :] + ramp[:, None] * (end - start)[..., None, :]


@dataclass
class BernsteinTrajectory:
    """Open-loop trajectories of M defenders: control points (M, n + 1, 3) on [0, t_final].

    ``C[:, 0]`` is each defender's initial position; ``C[:, 1] = C_0 + v_0 t_f / n`` fixes the
    initial velocity (the simulator's defenders start at rest, v_0 = 0). ``meta`` carries
    provenance (scenario, layout seed, mode, objective) into the saved file.
    """

    control_points: torch.Tensor
    t_final: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        c = torch.as_tensor(self.control_points)
        if not c.is_floating_point():
            c = c.double()
        if c.dim() != 3 or c.shape[-1] != 3 or c.shape[1] < 2:
            raise ValueError(f"control_points: expected (M, n + 1 >= 2, 3), got {tuple(c.shape)}")
        self.control_points = c
        self.t_final = float(self.t_final)

    # -- construction ----------------------------------------------------------------------------
    @classmethod
    def stationary(cls, positions, order: int, t_final: float, **meta: Any) -> BernsteinTrajectory:
        """Every control point at the initial position: defenders stay put."""
        p = torch.as_tensor(positions, dtype=torch.float64)
        return cls(p[:, None, :].expand(-1, order + 1, -1).clone(), t_final, dict(meta))

    @property
    def order(self) -> int:
        return self.control_points.shape[1] - 1

    @property
    def n_defenders(self) -> int:
        return self.control_points.shape[0]

    @property
    def initial_position(self) -> torch.Tensor:
        return self.control_points[:, 0]

    @property
    def initial_velocity(self) -> torch.Tensor:
        c = self.control_points
        return (c[:, 1] - c[:, 0]) * (self.order / self.t_final)

    # -- evaluation ------------------------------------------------------------------------------
    def derivative_control_points(self, k: int) -> torch.Tensor:
        """(M, n - k + 1, 3) control points of the k-th derivative (k = 2: accelerations)."""
        d = torch.as_tensor(difference_matrix(self.order, k, self.t_final), dtype=self.control_points.dtype)
        return torch.einsum("ij,mjc->mic", d, self.control_points)

    def evaluate(self, t, k: int = 0) -> torch.Tensor:
        """The k-th derivative at times ``t`` (array-like, seconds): (len(t), M, 3)."""
        tau = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)) / self.t_final, 0.0, 1.0)
        b = torch.as_tensor(basis_derivative(self.order, tau, k, self.t_final), dtype=self.control_points.dtype)
        return torch.einsum("tj,mjc->tmc", b, self.control_points)

    def on_grid(self, dt: float, n_steps: int, k: int = 0) -> torch.Tensor:
        """Positions (k = 0) at the simulator's grid t_j = j dt, j = 0..n_steps: (n_steps + 1, M, 3)."""
        return self.evaluate(np.arange(n_steps + 1) * dt, k)

    def max_abs_accel_cp(self) -> float:
        """Largest |component| of the acceleration control points (bounds |u_j(t)| for all t)."""
        if self.order < 2:
            return 0.0
        return float(self.derivative_control_points(2).abs().max())

    def elevate(self, times: int = 1) -> BernsteinTrajectory:
        return BernsteinTrajectory(elevate(self.control_points, times, axis=1), self.t_final, dict(self.meta))

    # -- files -----------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write an ``.npz`` with ``control_points``, ``t_final`` and JSON ``meta`` (atomic)."""
        import io

        from swarm_env.files import atomic_write_bytes

        path = Path(path)
        buf = io.BytesIO()
        np.savez(buf, kind=np.array("bernstein_trajectory"), control_points=self.control_points.detach().cpu().double().numpy(),
                 t_final=np.array(self.t_final), meta=np.array(json.dumps(self.meta, default=_jsonable)))
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> BernsteinTrajectory:
        from swarm_env.files import read_npz

        z = read_npz(path, ("control_points", "t_final"), "a Bernstein trajectory file (written by `swarm optimize`)")
        try:
            meta = json.loads(str(z["meta"])) if "meta" in z else {}
            return cls(torch.as_tensor(z["control_points"]), float(z["t_final"]), meta)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path}: not a valid Bernstein trajectory file ({exc})") from None


def _jsonable(o: Any) -> Any:
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)
