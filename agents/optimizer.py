"""Open-loop optimisation of Bernstein defender trajectories (MODEL.md "Objective", "Open-loop ...").

Problem: over the free control points X = C[:, 2:] (C_0 = the defenders' positions and
C_1 = C_0 + v_0 T / n fixed, T the horizon) minimise, under P1, P2 or P3, one of

* ``objective="log_hazard"`` (the default):
  J(X) = log H_0(t_f) - w_att * log D(t_f) + w_def * sum_k (Q^D_k(t_0) - Q^D_k(t_f)),
* ``objective="hazard"``:
  J(X) = H_0(t_f) + w_att * sum_i Q^A_i(t_f) + w_def * sum_k (Q^D_k(t_0) - Q^D_k(t_f)),

where H_0 = -log Q_0 is the HVU's accumulated hazard and D = sum_i Q^A_i(t_0) (1 - exp(-H^A_i))
the expected number of attackers destroyed, subject to |A_j,c| <= u_max for every acceleration
control point A = n (n - 1) / T^2 * second differences of C (and |V_j,c| <= v_max / sqrt 3 for
the velocity control points when ``defender_max_speed`` is set: the box of half-width
v_max / sqrt 3 lies inside the ball |v| <= v_max, so the bound holds for all t).

Why log H_0 (the default): every objective here is a monotone transform of Q_0(t_f) (plus
weights), so all have the paper's minimisers, but only log H_0 keeps its gradient where the model
already calls the HVU safe. With a good plan H_0 is 1e-27 in P2 while P0 still loses the HVU in
a third of the runs; H_0 and 1 - Q_0 are then flat (their gradient is of the size of H_0) and
the forward kernel's cap made them exactly flat, so the optimiser stopped at its first iterate.
log H_0 moves by one unit for every factor e of margin however safe the HVU already is, and it
is computed in log space for every distance (:func:`swarm_env.physics.log_hazards`), so neither
it nor its gradient has a floor. The attackers' term -log D does what the existing weight on
sum Q^A did near the fight (where D ~ N its gradient is that of sum Q^A, divided by D) and,
computed in log space too, keeps a gradient that points the defenders at the swarm when they are
far from it, where sum Q^A is flat: MODEL.md's "drift away from the fight". ``hazard`` is the
previous objective, kept for comparison (``swarm optimize --objective hazard``).

The same optimiser serves three callers. ``swarm optimize``: one plan for one layout. Robust
plans (``layouts = K``): one plan for the mean over K sampled attacker layouts (the defenders'
deployment is ours and fixed), the uncertain-parameter formulation of Walton et al. (Sensors
2022), using the batch dimension of the simulator. Receding-horizon re-planning
(:mod:`agents.mpc`): B independent plans from B measured states, one per engagement, in one
batched optimisation (:meth:`TrajectoryObjective.from_state`).

Method (why this one): **projected Adam in position control points**. Each iteration takes an
Adam step on X (an exact gradient from autograd through the simulator), then projects X onto the
feasible set in the Euclidean metric of the *position* control points. The constraint set splits
into independent polytopes (one per plan, defender and coordinate); with C_0, C_1 fixed the map
x -> A is lower triangular and invertible, so the projection is the bounded least-squares problem
min_z ||L^{-1} z - (y + L^{-1} b)|| over the box |z| <= u_max. It is solved for all polytopes at
once by a primal-dual active-set method (batched 14 x 14 solves, warm-started from the clipped
point; exact at convergence, the KKT conditions are checked) with scipy's BVLS as the fallback for
any polytope that has not converged; with a speed cap it is a small QP (SLSQP). The iterates are
feasible at every iteration (the bound holds for all t, by the convex hull property, not only on
the grid), and steps are measured in position units as MODEL.md advises. Full SLSQP over ~1000
variables would need many more objective evaluations per iteration; a reparametrisation in
acceleration control points satisfies the box trivially but is ill-conditioned (double
integration over t_f = 60 turns small steps into large displacements).

Starts: the stationary layout and a heuristic guess: the best, by one forward rollout, of
rest-to-rest moves to points on the swarm's predictable approach path (walls across the axis)
and to shells around the HVU, each scaled so that its acceleration control points satisfy the
bound. The best iterate over all starts is returned.

Precision: float32 by default (the hazards are accumulated as logs, which float32 holds to ~1e-6
relative); float64 is available (the finite-difference tests use it).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.optimize import lsq_linear, minimize

from swarm_env import Rollout, Scenario, SimState, Simulator, layout_set, load_scenario
from swarm_env.physics import log1mexp_of_log
from swarm_env.rng import training_layout_seeds

from .bernstein import BernsteinTrajectory, basis, difference_matrix, rest_to_rest

__all__ = [
    "OBJECTIVES",
    "OptimizeConfig",
    "OptimizeResult",
    "TrajectoryObjective",
    "TrajectoryProjection",
    "adam_iterations",
    "best_guess",
    "fit_move",
    "heuristic_guesses",
    "log_hazard_objective",
    "log_hazard_terms",
    "optimize_layouts",
    "optimize_trajectories",
]

_DTYPES = {"float32": torch.float32, "float64": torch.float64}
OBJECTIVES = ("log_hazard", "hazard")
# the attackers' weight when none is given: -log D under log_hazard (see the module docstring),
# none under the previous objective
DEFAULT_W_ATTACKERS = {"log_hazard": 1.0, "hazard": 0.0}


# -- constraints ---------------------------------------------------------------------------------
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


# -- objective -----------------------------------------------------------------------------------
def log_hazard_terms(log_h0: torch.Tensor, attacker_log_hazard: torch.Tensor, log_q_att0: torch.Tensor,
                     lost: torch.Tensor) -> dict[str, torch.Tensor]:
    """The pieces of the ``log_hazard`` J per engagement, each (B,): ``log_h0``, ``log_d``, ``lost``.

    Args:
        log_h0: (B,) log of the HVU's accumulated hazard (``Rollout.hvu_log_hazard[-1]``).
        attacker_log_hazard: (B, N) log of each attacker's accumulated hazard.
        log_q_att0: (B, N) log Q^A_i at the start (-1e30 for an attacker already destroyed).
        lost: (B,) defender Q lost, sum_k (Q^D_k(t_0) - Q^D_k(t_f)).
    """
    log_d = torch.logsumexp(log_q_att0 + log1mexp_of_log(attacker_log_hazard), -1)
    return dict(log_h0=log_h0, log_d=log_d, lost=lost)


def log_hazard_objective(terms: dict[str, torch.Tensor], w_attackers: float, w_defenders: float) -> torch.Tensor:
    """(B,) J = log H_0 - w_att log D + w_def * lost of each engagement (:func:`log_hazard_terms`)."""
    return terms["log_h0"] - w_attackers * terms["log_d"] + w_defenders * terms["lost"]


class TrajectoryObjective:
    """J of plans under one deterministic mode, with its gradient through the simulator, batched.

    The plans start from B engagement states at one time t_r (t = 0 for ``swarm optimize``) and
    span the rest of the engagement, [t_r, t_f]. ``shared=True``: one plan for every engagement
    (the defenders start from the same place in all of them; the objective aggregates over the
    batch: the robust plan over K attacker layouts); ``shared=False``: one plan per engagement
    (independent problems solved together: their objectives are summed, so each plan's gradient
    is its own problem's).

    Args:
        scenario: the scenario (its ``mode`` is overridden by ``mode``).
        mode: "P1", "P2" or "P3" (P0 is not differentiable).
        layout_seed: seed of the layout optimised for (:func:`swarm_env.initial_layout`): the
            defenders' deployment and, unless ``attacker_layouts`` is given, the attackers'.
        order: Bernstein order n.
        dtype: "float32" or "float64".
        w_attackers: weight of the attackers' term (None: the objective's default, 1 for
            ``log_hazard``, 0 for ``hazard``); w_defenders: weight of the defenders lost.
        objective: "log_hazard" or "hazard" (module docstring).
        attacker_layouts: seeds of K attacker layouts, all against the defenders of
            ``layout_seed`` (a robust plan when ``shared``).
        shared: one plan for the whole batch (default) or one per engagement.
    """

    def __init__(self, scenario: Scenario | str, mode: str = "P2", layout_seed: int = 0, order: int = 15,
                 dtype: str = "float32", w_attackers: float | None = None, w_defenders: float = 0.0,
                 objective: str = "log_hazard", *, attacker_layouts: Sequence[int] | None = None,
                 shared: bool = True) -> None:
        sc = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
        sc = _check_mode(sc, mode)
        seeds = [int(layout_seed)] if attacker_layouts is None else [int(s) for s in attacker_layouts]
        if not seeds:
            raise ValueError("attacker_layouts: give at least one layout seed")
        both, dfd = layout_set(sc, layout_seed, [int(layout_seed), *seeds], dtype=torch.float64)
        att, atts = both[0], both[1:]  # the nominal attackers, and the batch's
        sim = Simulator(sc, batch_size=len(seeds), seed=layout_seed, dtype=_DTYPES[_check_dtype(dtype)])
        state = sim.reset(attacker_pos=atts, defender_pos=dfd)
        self._setup(sim, state, order, w_attackers, w_defenders, objective, shared)
        self.layout_seed, self.attacker_layouts = int(layout_seed), seeds
        self.attacker_pos, self.defender_pos = att, dfd

    @classmethod
    def from_state(cls, scenario: Scenario, state: SimState, mode: str = "P2", order: int = 15,
                   dtype: torch.dtype = torch.float32, w_attackers: float | None = None, w_defenders: float = 0.0,
                   objective: str = "log_hazard", shared: bool = False,
                   window: float | None = None) -> TrajectoryObjective:
        """Plans from measured engagement states (all at the same step), one per engagement.

        P0 states enter as they are: their alive flags are Q in {0, 1}, which P1-P3 read as
        "destroyed" (Q = 0 gives c = e = 0: no force, no fire) or "intact". ``window``: the
        plans span the rest of the engagement, but the objective is evaluated over the next
        ``window`` seconds only (a prediction horizon; None: to t_final).
        """
        sc = _check_mode(scenario, mode)
        steps = state.step
        if bool((steps != steps[0]).any()):
            raise ValueError("from_state: every engagement must be at the same step")
        b = state.attacker_pos.shape[0]
        sim = Simulator(sc, batch_size=b, seed=0, dtype=dtype, device=state.attacker_pos.device)
        st = SimState(**{f.name: getattr(state, f.name).detach().to(dtype) if getattr(state, f.name).is_floating_point()
                         else getattr(state, f.name).detach() for f in fields(state)})
        if mode != "P3":  # P3 reads the flags as its own threshold indicators
            st = all_flags_alive(st)
        sim.set_state(st)
        obj = cls.__new__(cls)
        obj._setup(sim, st, order, w_attackers, w_defenders, objective, shared, window)
        obj.layout_seed, obj.attacker_layouts = None, None
        obj.attacker_pos, obj.defender_pos = st.attacker_pos.double(), st.defender_pos.double()
        return obj

    def _setup(self, sim: Simulator, state: SimState, order: int, w_attackers: float | None, w_defenders: float,
               objective: str, shared: bool, window: float | None = None) -> None:
        if objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {objective!r}")
        self.sim, self.start, self.scenario = sim, state, sim.scenario
        self.mode, self.order, self.objective, self.shared = sim.mode, int(order), objective, bool(shared)
        self.dtype = sim.dtype
        w_att = DEFAULT_W_ATTACKERS[objective] if w_attackers is None else w_attackers
        for name, w in (("w_attackers", w_att), ("w_defenders", w_defenders)):
            if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {w!r}")
        self.w_attackers, self.w_defenders = float(w_att), float(w_defenders)
        sc, n = self.scenario, self.order
        k0 = int(state.step[0])
        self.start_step, self.n_steps = k0, sc.n_steps - k0
        if self.n_steps < 1:
            raise ValueError("no time left to plan for: the engagements are at t_final")
        self.t_start = k0 * sc.dt
        self.horizon = sc.t_final - self.t_start
        pos = state.defender_pos.detach().double().cpu().numpy()  # (B, M, 3)
        vel = state.defender_vel.detach().double().cpu().numpy()
        fixed = np.stack([pos, pos + vel * (self.horizon / n)], axis=2)  # (B, M, 2, 3): C_0, C_1
        if self.shared:
            if not np.allclose(fixed, fixed[:1], atol=1e-9):
                raise ValueError("a shared plan needs the defenders to start alike in every engagement")
            fixed = fixed[0]
        self.fixed = fixed
        # the steps the objective looks at: all that remain, or a prediction window
        self.n_eval_steps = self.n_steps if window is None else max(1, min(self.n_steps, round(window / sc.dt)))
        tau = (np.arange(self.n_eval_steps + 1) * sc.dt) / self.horizon
        self._basis = torch.as_tensor(basis(n, np.clip(tau, 0, 1)), dtype=self.dtype, device=sim.device)
        self._fixed_t = torch.as_tensor(fixed, dtype=self.dtype, device=sim.device)
        self.projection = TrajectoryProjection(n, self.horizon, sc.defender_max_accel, sc.defender_max_speed, fixed)
        q_att = state.attacker_q.detach()
        self._log_q_att0 = torch.where(q_att > 0, q_att.clamp(min=1e-300).log(), -1e30)
        self._q_def0 = state.defender_q.detach()
        self._active = state.hvu_q.detach() > 0  # a destroyed HVU has nothing left to protect
        self.n_evals = 0

    # -- shapes and conversions ------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.sim.batch_size

    @property
    def n_problems(self) -> int:
        return 1 if self.shared else self.batch_size

    @property
    def free_shape(self) -> tuple[int, ...]:
        m = self.scenario.n_defenders
        return (m, self.order - 1, 3) if self.shared else (self.batch_size, m, self.order - 1, 3)

    def stationary_free(self) -> np.ndarray:
        """Every free control point at C_1 (at rest: the defenders stay put)."""
        return np.repeat(self.fixed[..., 1:2, :], self.order - 1, axis=-2)

    def control_points(self, x: np.ndarray | torch.Tensor) -> np.ndarray:
        x = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
        return np.concatenate([self.fixed, x.astype(np.float64)], axis=-2)

    def trajectory(self, x: np.ndarray, **meta: Any) -> BernsteinTrajectory:
        """The (shared) plan as a file-ready trajectory (plans from t = 0 only)."""
        if not self.shared or self.start_step != 0:
            raise ValueError("trajectory(): only a shared plan from t = 0 is a BernsteinTrajectory")
        info = dict(scenario=self.scenario.name, layout_seed=self.layout_seed, mode=self.mode, order=self.order,
                    u_max=self.scenario.defender_max_accel, v_max=self.scenario.defender_max_speed,
                    objective=self.objective)
        if self.attacker_layouts is not None and self.attacker_layouts != [self.layout_seed]:
            info["attacker_layouts"] = list(self.attacker_layouts)
        info.update(meta)
        return BernsteinTrajectory(torch.as_tensor(self.control_points(x)), self.scenario.t_final, info)

    def grid(self, x_t: torch.Tensor) -> torch.Tensor:
        """Positions on the remaining step grid: (T+1, M, 3) shared, (T+1, B, M, 3) per engagement."""
        c = torch.cat([self._fixed_t, x_t], dim=-2)
        return torch.einsum("tj,...mjc->t...mc", self._basis, c)

    def _run(self, x_t: torch.Tensor, record: bool = False, sim: Simulator | None = None) -> Rollout:
        sim = sim or self.sim
        sim.set_state(self.start)
        self.n_evals += 1
        return sim.rollout(defender_pos=self.grid(x_t), record_positions=record,
                           log_hazard=self.objective == "log_hazard" and sim.mode != "P0")

    # -- the objective ---------------------------------------------------------------------------
    def _terms(self, h: Rollout) -> dict[str, torch.Tensor]:
        """Per-engagement pieces of J, each (B,)."""
        lost = (self._q_def0 - h.defender_q[-1]).sum(-1)
        if self.objective == "log_hazard":
            return log_hazard_terms(h.hvu_log_hazard[-1], h.attacker_log_hazard, self._log_q_att0, lost)
        return dict(h0=h.hvu_log_q[0] - h.hvu_log_q[-1], survivors=h.attacker_q[-1].sum(-1), lost=lost)

    def _losses(self, h: Rollout) -> torch.Tensor:
        """(P,) objective of each problem (P = 1 shared, B per engagement)."""
        t = self._terms(h)
        act = self._active
        if self.objective == "log_hazard":
            if self.shared:  # robust: log of the mean hazard, log of the mean kills, mean losses
                k = math.log(max(1, int(act.sum())))
                lh = torch.logsumexp(torch.where(act, t["log_h0"], -1e30), 0) - k
                ld = torch.logsumexp(torch.where(act, t["log_d"], -1e30), 0) - k
                return (lh - self.w_attackers * ld + self.w_defenders * (t["lost"] * act).sum() / max(1, int(act.sum())))[None]
            j = log_hazard_objective(t, self.w_attackers, self.w_defenders)
        else:
            j = t["h0"] + self.w_attackers * t["survivors"] + self.w_defenders * t["lost"]
            if self.shared:
                return ((j * act).sum() / max(1, int(act.sum())))[None]
        return torch.where(act, j, 0.0)

    def _infos(self, h: Rollout, losses: np.ndarray) -> list[dict[str, float]]:
        with torch.no_grad():
            t = {k: v.detach().double().cpu() for k, v in self._terms(h).items()}
            if self.objective == "log_hazard":
                log_h = t["log_h0"]
            else:
                log_h = torch.log(t["h0"].clamp(min=1e-300))
            haz = log_h.exp()
            one_minus_q0 = -torch.expm1(-haz)
            destroyed = (self.start.attacker_q.double().cpu() - h.attacker_q[-1].detach().double().cpu()).sum(-1)
            lost = t["lost"]
        rows = [dict(hazard=float(haz[b]), log10_hazard=float(log_h[b]) / math.log(10.0),
                     one_minus_q0=float(one_minus_q0[b]), attackers_destroyed=float(destroyed[b]),
                     defenders_lost=float(lost[b])) for b in range(self.batch_size)]
        if self.shared:  # the mean over the layouts (all of them, the destroyed-HVU ones included)
            mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
            mean["log10_hazard"] = float(torch.logsumexp(log_h, 0) - math.log(len(rows))) / math.log(10.0)
            rows = [mean]
        for r, v in zip(rows, losses):
            r["objective"] = float(v)
        return rows

    def evaluate(self, x: np.ndarray, grad: bool = False) -> tuple[np.ndarray, np.ndarray | None, list[dict]]:
        """J of each problem (P,), dJ/dx (x's shape, float64) when ``grad``, and per-problem infos."""
        if grad:  # enable_grad: a controller re-planning inside an evaluation's no_grad rollout
            with torch.enable_grad():
                x_t = torch.as_tensor(np.asarray(x), dtype=self.dtype, device=self.sim.device).clone().requires_grad_(True)
                h = self._run(x_t)
                losses = self._losses(h)
                losses.sum().backward()
            g = x_t.grad.detach().double().cpu().numpy()
        else:
            with torch.no_grad():
                h = self._run(torch.as_tensor(np.asarray(x), dtype=self.dtype, device=self.sim.device))
                losses = self._losses(h)
            g = None
        j = losses.detach().double().cpu().numpy()
        return j, g, self._infos(h, j)

    def value(self, x: np.ndarray) -> tuple[float, dict[str, float]]:
        """J(x) by one forward rollout (no gradient): the sum over problems, and the first's info."""
        j, _, infos = self.evaluate(x)
        return float(j.sum()), infos[0]

    def value_and_grad(self, x: np.ndarray) -> tuple[float, np.ndarray, dict[str, float]]:
        """J(x) and dJ/dx (same shape as x, float64) by reverse-mode autograd through the rollout."""
        j, g, infos = self.evaluate(x, grad=True)
        return float(j.sum()), g, infos[0]

    def rollout(self, x: np.ndarray, mode: str | None = None) -> Rollout:
        """A recorded rollout of x (optionally in another deterministic mode), for figures."""
        sim = self.sim if mode in (None, self.mode) else Simulator(self.scenario, self.batch_size, seed=0,
                                                                  dtype=self.dtype, mode=mode)
        with torch.no_grad():
            return self._run(torch.as_tensor(x, dtype=self.dtype), record=True, sim=sim)


def all_flags_alive(state: SimState) -> SimState:
    """``state`` with every alive flag true: how P1 and P2 read a measured (e.g. P0) state.

    In P1 and P2 the alive flags stay true and Q says who is destroyed (Q = 0 gives c = e = 0);
    a P0 state's flags are already its Q in {0, 1}.
    """
    return replace(state, attacker_alive=torch.ones_like(state.attacker_alive),
                   defender_alive=torch.ones_like(state.defender_alive), hvu_alive=torch.ones_like(state.hvu_alive))


def _check_mode(sc: Scenario, mode: str) -> Scenario:
    if mode not in ("P1", "P2", "P3"):
        raise ValueError(f"mode must be P1, P2 or P3 for gradient-based optimisation, got {mode!r}")
    return sc.replace(mode=mode)


def _check_dtype(dtype: str) -> str:
    if dtype not in _DTYPES:
        raise ValueError(f"dtype must be one of {sorted(_DTYPES)}, got {dtype!r}")
    return dtype


# -- the one optimiser loop ----------------------------------------------------------------------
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
                    ) -> AdamState:
    """Projected Adam on ``obj`` from ``st`` until ``st.it == total`` (or ``stop()``): the one loop.

    Each iteration: J and dJ/dx of every problem by one batched rollout with autograd, Adam's
    moments (elementwise, so batched problems stay independent), a step of ``_lr`` (cosine decay
    from ``lr`` to ``lr_final`` over ``total``) in position units, the projection. The iterate is
    offered to the per-problem best before it moves; the last iterate is evaluated at the end.
    Safeguard: a problem whose iterate lands more than :func:`rejection_margin` above its best
    goes back to its best iterate with its first moment cleared and its step halved (the
    landscape of log-hazards has cliffs where an attacker slips through).
    """
    b1, b2, eps = 0.9, 0.999, 1e-12
    axes = tuple(range(-3, 0))  # a plan's axes (M, n - 1, 3): the normalisation is per problem
    while st.it < total and not (stop is not None and stop()):
        it = st.it
        losses, g, infos = obj.evaluate(st.x, grad=True)
        if not np.all(np.isfinite(losses)) or not np.all(np.isfinite(g)):
            raise FloatingPointError(f"non-finite objective or gradient at iteration {it}")
        st.offer(st.x, losses, infos, it, obj.shared)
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
    return st


# -- initial guesses -----------------------------------------------------------------------------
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


def optimize_layouts(scenario: Scenario | str, attacker_layouts: Sequence[int], *, mode: str = "P2",
                     layout_seed: int = 0, order: int = 15, iters: int = 60, lr: float = 0.3, lr_final: float = 0.03,
                     objective: str = "log_hazard", w_attackers: float | None = None, w_defenders: float = 0.0,
                     dtype: str = "float32", progress: bool = False) -> dict[str, Any]:
    """One plan per attacker layout, all optimised together (independent problems, one batch).

    The per-layout open-loop baseline of the held-out comparisons: each layout's best heuristic
    guess, then ``iters`` projected-Adam iterations of the one loop. Returns ``control_points``
    (L, M, n + 1, 3), per-layout ``infos``, ``wall_s`` and ``wall_s_per_layout``.
    """
    t0 = time.perf_counter()
    sc = load_scenario(scenario) if not isinstance(scenario, Scenario) else scenario
    obj = TrajectoryObjective(sc, mode, layout_seed, order, dtype, w_attackers, w_defenders, objective,
                              attacker_layouts=list(attacker_layouts), shared=False)
    x0, labels = best_guess(obj)
    j0, _, info0 = obj.evaluate(x0)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iters, desc=f"optimise {len(attacker_layouts)} layouts", leave=True)
    st = adam_iterations(obj, AdamState.start(x0, j0, info0), iters, lr, lr_final,
                         on_iteration=(lambda s, loss, info: bar.update(1)) if bar is not None else None)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    return dict(control_points=obj.control_points(st.best_x), infos=st.best_info, guesses=labels,
                initial=info0, wall_s=wall, wall_s_per_layout=wall / len(attacker_layouts),
                layouts=list(attacker_layouts), layout_seed=layout_seed, mode=mode, order=order)


# -- the optimiser -------------------------------------------------------------------------------
@dataclass
class OptimizeConfig:
    """Settings of :func:`optimize_trajectories` (all written to the run folder)."""

    scenario: str = "paper_100v25"
    mode: str = "P2"
    order: int = 15
    layout_seed: int = 0
    iters: int = 100  # Adam iterations from the heuristic start
    stationary_iters: int = 10  # Adam iterations from the stationary start
    starts: tuple[str, ...] = ("heuristic", "stationary")
    lr: float = 0.3  # initial step in position units (cosine decay to lr_final)
    lr_final: float = 0.03
    objective: str = "log_hazard"  # or "hazard" (the module docstring says why)
    w_attackers: float | None = None  # None: the objective's default (log_hazard 1, hazard 0)
    w_defenders: float = 0.0
    layouts: int = 1  # K > 1: one robust plan for K attacker layouts (training_layout_seeds)
    dtype: str = "float32"
    checkpoint_every: int = 5
    time_limit: float | None = None  # seconds for the whole run (iterations stop, results are written)
    overrides: dict[str, Any] = field(default_factory=dict)  # scenario field overrides

    def __post_init__(self) -> None:
        self.starts = tuple(self.starts)
        for name in ("order", "layout_seed", "iters", "stationary_iters", "layouts", "checkpoint_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        for name, lo in (("iters", 0), ("stationary_iters", 0), ("layout_seed", 0), ("layouts", 1),
                         ("checkpoint_every", 1), ("order", 3)):
            if getattr(self, name) < lo:
                raise ValueError(f"{name} must be >= {lo}, got {getattr(self, name)!r}")
        for name in ("lr", "lr_final"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if self.time_limit is not None and not (math.isfinite(self.time_limit) and self.time_limit > 0):
            raise ValueError(f"time_limit must be a positive number of seconds or None, got {self.time_limit!r}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        for name in ("w_attackers", "w_defenders"):
            w = getattr(self, name)
            if w is not None and not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {w!r}")
        if not self.starts:
            raise ValueError("starts: give at least one of 'heuristic', 'stationary'")
        bad = [s for s in self.starts if s not in ("heuristic", "stationary")]
        if bad:
            raise ValueError(f"starts: unknown start(s) {bad}: use 'heuristic' and/or 'stationary'")
        _check_dtype(self.dtype)
        if self.mode not in ("P1", "P2", "P3"):
            raise ValueError(f"mode must be P1, P2 or P3 for gradient-based optimisation, got {self.mode!r}")

    def problem(self) -> dict[str, Any]:
        """The fields that define the problem and its iterates (what a checkpoint must match)."""
        skip = {"checkpoint_every", "time_limit"}
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items() if k not in skip}


@dataclass
class OptimizeResult:
    trajectory: BernsteinTrajectory
    x: np.ndarray
    info: dict[str, float]
    starts: list[dict[str, Any]]
    history: list[dict[str, Any]]
    objective: TrajectoryObjective
    wall_s: float


def build_objective(cfg: OptimizeConfig) -> TrajectoryObjective:
    """The objective ``cfg`` describes (robust over ``cfg.layouts`` attacker layouts when K > 1)."""
    sc = load_scenario(cfg.scenario, **cfg.overrides)
    layouts = None
    if cfg.layouts > 1:  # the nominal layout and K - 1 sampled ones (never the held-out seeds)
        layouts = [cfg.layout_seed, *training_layout_seeds(cfg.layouts - 1, offset=cfg.layout_seed)]
    return TrajectoryObjective(sc, cfg.mode, cfg.layout_seed, cfg.order, cfg.dtype, cfg.w_attackers, cfg.w_defenders,
                               cfg.objective, attacker_layouts=layouts, shared=True)


# -- checkpoints: tensors, JSON-like values, loaded with weights_only=True (no code runs) ----------
def _to_saved(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(o))
    if isinstance(o, dict):
        return {k: _to_saved(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_to_saved(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    return o


def _from_saved(o: Any) -> Any:
    if isinstance(o, torch.Tensor):
        return o.numpy()
    if isinstance(o, dict):
        return {k: _from_saved(v) for k, v in o.items()}
    if isinstance(o, list):
        return [_from_saved(v) for v in o]
    return o


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    import io

    from train.runs import atomic_write_bytes

    buf = io.BytesIO()
    torch.save(_to_saved(state), buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: Path, problem: dict[str, Any]) -> dict[str, Any]:
    """The optimiser state in ``path``, refusing a file made for another problem (fields named)."""
    try:
        state = _from_saved(torch.load(path, weights_only=True, map_location="cpu"))
    except Exception as exc:  # a corrupt, truncated or foreign file
        raise ValueError(f"{path}: not a readable optimiser checkpoint ({type(exc).__name__}: {exc}); "
                         "delete it to start afresh") from None
    if not isinstance(state, dict) or "problem" not in state:
        raise ValueError(f"{path}: not an optimiser checkpoint of this version (no 'problem'); delete it to start afresh")
    saved = state["problem"]
    diff = sorted(k for k in set(saved) | set(problem) if _canon(saved.get(k)) != _canon(problem.get(k)))
    if diff:
        items = ", ".join(f"{k}: checkpoint {saved.get(k)!r}, now {problem.get(k)!r}" for k in diff)
        raise ValueError(f"{path} was made for another problem ({items}): resume with the same settings, "
                         "or use a fresh --out")
    return state


def _canon(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return [_canon(x) for x in v]
    if isinstance(v, dict):
        return {k: _canon(x) for k, x in sorted(v.items())}
    return v


def optimize_trajectories(cfg: OptimizeConfig, checkpoint: str | Path | None = None, resume: bool = False,
                          progress: bool = True, log: Callable[[str], None] | None = None) -> OptimizeResult:
    """Projected Adam over the free control points from each start; the best iterate wins.

    Args:
        cfg: the settings.
        checkpoint: file to write the optimiser state to every ``cfg.checkpoint_every`` iterations
            (torch tensors and plain values, read back with ``weights_only=True``).
        resume: continue from ``checkpoint`` when it exists; a checkpoint made for another problem
            (scenario, overrides, mode, order, objective, weights, layouts, starts, budgets) is
            refused with the differing fields named.
        progress: show a tqdm bar with the objective and 1 - Q_0(t_f).
        log: where to send one-line messages (default: nothing).
    """
    from tqdm.auto import tqdm

    say = log or (lambda s: None)
    t_start = time.perf_counter()
    obj = build_objective(cfg)
    proj = obj.projection
    problem = {**cfg.problem(), "scenario_resolved": obj.scenario.to_dict()}

    state: dict[str, Any] = dict(start_idx=0, adam=None, best=None, starts=[], history=[], elapsed=0.0,
                                 start_label="", start_info=None)
    ckpt = Path(checkpoint) if checkpoint is not None else None
    if resume and ckpt is not None and ckpt.exists():
        state = load_checkpoint(ckpt, problem)
        say(f"resumed from {ckpt}: start {state['start_idx']}, iteration {(state['adam'] or {}).get('it', 0)}")
    elapsed0 = float(state.get("elapsed", 0.0))

    def save_ckpt() -> None:
        if ckpt is not None:
            state["elapsed"] = elapsed0 + time.perf_counter() - t_start
            save_checkpoint(ckpt, {**state, "problem": problem})

    def out_of_time() -> bool:
        return cfg.time_limit is not None and elapsed0 + time.perf_counter() - t_start > cfg.time_limit

    while state["start_idx"] < len(cfg.starts):
        start = cfg.starts[state["start_idx"]]
        total = cfg.iters if start != "stationary" else cfg.stationary_iters
        if state["adam"] is None:  # fresh start
            if start == "stationary":
                x0, label = proj(obj.stationary_free()), "stationary"
            else:
                x0, labels = best_guess(obj, say)
                label = labels[0]
            j0, _, info0 = obj.evaluate(x0)
            state["adam"] = asdict(AdamState.start(x0, j0, info0))
            state.update(start_label=label, start_info=info0[0])
            say(f"start {start} ({label}): J = {j0[0]:.6g}, 1 - Q0 = {info0[0]['one_minus_q0']:.4g}")
        st = AdamState(**state["adam"])
        bar = tqdm(total=total, initial=st.it, desc=f"optimise [{start}]", disable=not progress, leave=True)

        def record(s: AdamState, loss: float, info: dict[str, float], start: str = start, bar: Any = bar) -> None:
            state["history"].append(dict(start=start, it=s.it - 1, **info,
                                         time=elapsed0 + time.perf_counter() - t_start))
            bar.set_postfix(J=f"{loss:.5g}", one_minus_q0=f"{info['one_minus_q0']:.4g}")
            bar.update(1)
            if s.it % cfg.checkpoint_every == 0:
                state["adam"] = asdict(s)
                save_ckpt()

        try:
            st = adam_iterations(obj, st, total, cfg.lr, cfg.lr_final, stop=out_of_time, on_iteration=record)
        except FloatingPointError as exc:
            say(f"{exc}: stopping this start")
        bar.close()
        sb = dict(x=st.best_x, loss=float(st.best_loss[0]), info=st.best_info[0], it=int(st.best_it[0]))
        state["starts"].append(dict(start=start, guess=state["start_label"], iterations=st.it,
                                    initial=state["start_info"], best=sb["info"], best_iteration=sb["it"]))
        if state["best"] is None or sb["loss"] < state["best"]["loss"]:
            state["best"] = dict(sb, start=start)
        say(f"start {start}: best J = {sb['loss']:.6g}, 1 - Q0 = {sb['info']['one_minus_q0']:.4g} "
            f"(iteration {sb['it']})")
        state.update(start_idx=state["start_idx"] + 1, adam=None)
        save_ckpt()
        if out_of_time():
            say("time limit reached")
            break

    best = state["best"]
    if best is None:
        raise RuntimeError("the time limit ran out before the first start was evaluated: raise --time-limit")
    assert proj.violation(best["x"]) <= 1e-9, "best iterate violates the acceleration bound"
    traj = obj.trajectory(best["x"], objective_value=best["loss"], one_minus_q0=best["info"]["one_minus_q0"],
                          start=best["start"], config=asdict(cfg))
    return OptimizeResult(traj, best["x"], best["info"], state["starts"], state["history"], obj,
                          elapsed0 + time.perf_counter() - t_start)
