"""The feasible set of the plans and the Euclidean projection onto it (see :mod:`agents.optimizer`)."""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import lsq_linear, minimize

from ..bernstein import difference_matrix

__all__ = ["TrajectoryProjection"]


class TrajectoryProjection:
    """Euclidean projection of free control points onto the acceleration (and speed) box, batched.

    Args:
        order: n. t_final: the horizon T the plans span (t_f for a plan from t = 0).
        u_max: acceleration bound per component. v_max: speed cap or None.
        fixed: (..., M, 2, 3) the fixed control points C_0, C_1 (default for every call).
        margin: relative safety margin on the bounds (the projection is exact up to solver
            tolerance; the margin keeps rounding from landing a hair outside).

    Free control points have shape (..., M, n - 1, 3), matching ``fixed``'s leading dimensions.
    """

    def __init__(self, order: int, t_final: float, u_max: float, v_max: float | None,
                 fixed: np.ndarray | None = None, margin: float = 1e-6) -> None:
        if order < 3:
            raise ValueError(f"order must be >= 3 (two control points are fixed, one must be free), got {order}")
        n = order
        self.order, self.t_final = n, float(t_final)
        self.u_max = float(u_max) * (1.0 - margin)
        self.v_max = None if v_max is None else float(v_max) / math.sqrt(3.0) * (1.0 - margin)
        self.fixed = None if fixed is None else np.asarray(fixed, dtype=np.float64)
        d2 = difference_matrix(n, 2, t_final)  # (n - 1, n + 1)
        self._d2_fixed, self.L = d2[:, :2], d2[:, 2:]  # L lower triangular, invertible
        self.L_inv = np.linalg.inv(self.L)
        self._h = self.L_inv.T @ self.L_inv  # Hessian of the projection in acceleration coordinates
        d1 = difference_matrix(n, 1, t_final)  # (n, n + 1)
        self._d1_fixed, self.G1 = d1[:, :2], d1[:, 2:]

    def _fixed(self, fixed: np.ndarray | None) -> np.ndarray:
        f = self.fixed if fixed is None else np.asarray(fixed, dtype=np.float64)
        if f is None:
            raise ValueError("TrajectoryProjection: no fixed control points given")
        return f

    def accel(self, x: np.ndarray, fixed: np.ndarray | None = None) -> np.ndarray:
        """Acceleration control points (..., M, n - 1, 3) of free points ``x``."""
        f = self._fixed(fixed)
        return np.einsum("ij,...jc->...ic", self.L, x) + np.einsum("ij,...jc->...ic", self._d2_fixed, f)

    def velocity(self, x: np.ndarray, fixed: np.ndarray | None = None) -> np.ndarray:
        f = self._fixed(fixed)
        return np.einsum("ij,...jc->...ic", self.G1, x) + np.einsum("ij,...jc->...ic", self._d1_fixed, f)

    def violation(self, x: np.ndarray, fixed: np.ndarray | None = None) -> float:
        """Largest excess of any control point over its bound (<= 0 when feasible)."""
        v = float(np.abs(self.accel(x, fixed)).max() - self.u_max / (1.0 - 1e-6))
        if self.v_max is not None:
            v = max(v, float(np.abs(self.velocity(x, fixed)).max() - self.v_max / (1.0 - 1e-6)))
        return v

    def __call__(self, y: np.ndarray, fixed: np.ndarray | None = None) -> np.ndarray:
        y = np.asarray(y, dtype=np.float64)
        f = np.broadcast_to(self._fixed(fixed), (*y.shape[:-2], 2, 3))
        n1 = self.order - 1
        # one row per polytope (plan, defender, coordinate): (P, n - 1)
        yp = np.moveaxis(y, -1, -2).reshape(-1, n1)
        bp = np.moveaxis(np.einsum("ij,...jc->...ic", self._d2_fixed, f), -1, -2).reshape(-1, n1)
        acc = yp @ self.L.T + bp
        bad = np.abs(acc).max(-1) > self.u_max
        if self.v_max is not None:
            gp = np.moveaxis(np.einsum("ij,...jc->...ic", self._d1_fixed, f), -1, -2).reshape(-1, n1 + 1)
            bad |= np.abs(yp @ self.G1.T + gp).max(-1) > self.v_max
        out = yp.copy()
        idx = np.flatnonzero(bad)
        if idx.size:
            if self.v_max is None:
                out[idx] = self._project_box(yp[idx], bp[idx])
            else:
                fp = np.moveaxis(f, -1, -2).reshape(-1, 2)
                for p in idx:
                    out[p] = self._project_qp(yp[p], bp[p], gp[p], fp[p, 1])
        shape = (*y.shape[:-2], 3, n1)
        return np.moveaxis(out.reshape(shape), -1, -2)

    def _project_box(self, y: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Exact projections of the rows of ``y`` (P, n - 1), batched primal-dual active sets.

        In acceleration coordinates z = L x + b the problem is min 1/2 z^T H z - f^T z over
        |z| <= u with H = L^-T L^-1, f = L^-T (y + L^-1 b). Active sets start from the clipped
        point and are updated by the multipliers (Hintermueller, Ito, Kunisch 2002) until they
        repeat; rows that have not converged in 40 rounds go to scipy's BVLS.
        """
        u = self.u_max
        h, li = self._h, self.L_inv
        c = y + b @ li.T
        f = c @ li  # (P, n - 1) = (L^-T c)^T rows
        z0 = y @ self.L.T + b
        up, lo = z0 > u, z0 < -u
        n1 = y.shape[1]
        eye = np.eye(n1, dtype=bool)
        scale = float(np.abs(h).max())
        z = np.clip(z0, -u, u)
        done = np.zeros(len(y), dtype=bool)
        for _ in range(40):
            todo = np.flatnonzero(~done)
            if not todo.size:
                break
            upt, lot = up[todo], lo[todo]
            free = ~(upt | lot)
            za = np.where(upt, u, np.where(lot, -u, 0.0))
            rhs = np.where(free, f[todo] - za @ h, za)
            hm = np.where(free[:, :, None] & free[:, None, :], h, 0.0) + (eye & ~free[:, :, None])
            zt = np.linalg.solve(hm, rhs[..., None])[..., 0]
            lam = np.where(free, 0.0, f[todo] - zt @ h)  # minus the gradient on the active set
            new_up = lam + scale * (zt - u) > 0
            new_lo = lam + scale * (zt + u) < 0
            conv = (new_up == upt).all(-1) & (new_lo == lot).all(-1)
            z[todo] = zt
            up[todo], lo[todo] = new_up, new_lo
            done[todo[conv]] = True
        for p in np.flatnonzero(~done | (np.abs(z).max(-1) > u * (1 + 1e-9))):  # the fallback (rare)
            res = lsq_linear(li, c[p], bounds=(-u, u), method="bvls", tol=1e-12)
            z[p] = res.x
        z = np.clip(z, -u, u)
        return (z - b) @ li.T

    def _project_qp(self, y: np.ndarray, b: np.ndarray, g: np.ndarray, rest: float) -> np.ndarray:
        a_mat = np.vstack([self.L, -self.L, self.G1, -self.G1])
        a_vec = np.concatenate([self.u_max - b, self.u_max + b, self.v_max - g, self.v_max + g])
        res = minimize(lambda x: 0.5 * float((x - y) @ (x - y)), y, jac=lambda x: x - y, method="SLSQP",
                       constraints=[{"type": "ineq", "fun": lambda x: a_vec - a_mat @ x, "jac": lambda x: -a_mat}],
                       options={"maxiter": 200, "ftol": 1e-14})
        x = res.x
        # a final feasibility guard: shrink towards the feasible rest point (all C = C_1) if needed
        x0 = np.full_like(y, rest)
        for _ in range(60):
            if np.all(a_mat @ x <= a_vec + 1e-12):
                break
            x = x0 + 0.9 * (x - x0)
        return x

