"""Receding-horizon re-planning (model predictive control) of Bernstein defender plans.

:class:`RecedingHorizonController` is a closed-loop controller: it tracks a plan
(:class:`~agents.tracking.PlanTracker`) and, every ``replan_every`` seconds, re-optimises the
rest of the plan of every engagement from that engagement's measured state:

* the model is P2 (or P1 / P3: ``mode``) started from the measured positions and velocities;
  in P0 the realised alive flags enter as Q in {0, 1}, so the new plan knows which attackers
  and defenders are actually gone;
* the new plan is continuous in position and velocity at the re-plan time (C_0 = the measured
  position, C_1 = C_0 + w T / n over the remaining horizon T), so the acceleration bound holds
  for all t, and it is warm-started from the previous plan shifted in time (de Casteljau
  subdivision, :func:`agents.bernstein.subdivide`);
* ``iters`` projected-Adam iterations of the one optimiser (:func:`agents.optimizer.adam_iterations`)
  on the batch: every engagement of the evaluation batch re-plans in one batched optimisation,
  each on its own state (:meth:`agents.optimizer.TrajectoryObjective.from_state`); the best
  iterate per engagement is kept, the warm start included, so a re-plan never makes the plan
  worse in the model.

``stats`` records the re-plans (time, wall seconds, batch) for the cost tables.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from swarm_env import SimState, Simulator

from .bernstein import BernsteinTrajectory, subdivide
from .optimizer import AdamState, TrajectoryObjective, adam_iterations, best_guess
from .tracking import PlanTracker

__all__ = ["RecedingHorizonController"]


class RecedingHorizonController:
    """Track a plan and re-plan it every ``replan_every`` seconds from the measured state.

    Args:
        plan: the plan at t = 0 (a :class:`BernsteinTrajectory`, e.g. from ``swarm optimize``),
            or None: each engagement starts from its best heuristic guess (one batched rollout
            per guess, counted in the re-plan cost) and re-plans at t = 0.
        replan_every: seconds between re-plans.
        iters: projected-Adam iterations per re-plan.
        mode: the model re-planned in ("P2" default, "P1", "P3").
        order: Bernstein order of the re-planned rest (default: the plan's, else 15).
        lr, lr_final: Adam's step, in position units (cosine decay over ``iters``).
        objective, w_attackers, w_defenders: as :class:`agents.optimizer.TrajectoryObjective`.
        min_horizon: no re-plan when less than this many seconds remain.
        omega: bandwidth of the tracking feedback (:class:`PlanTracker`).
        check_start: as :class:`PlanTracker` (False: a plan from another layout is tracked from
            wherever the defenders start).
    """

    open_loop = False
    name = "mpc"

    def __init__(self, plan: BernsteinTrajectory | None = None, replan_every: float = 5.0, iters: int = 3,
                 mode: str = "P2", order: int | None = None, lr: float = 0.3, lr_final: float | None = None,
                 objective: str = "log_hazard", w_attackers: float | None = None, w_defenders: float = 0.0,
                 min_horizon: float = 2.0, omega: float = 1.0, check_start: bool = True) -> None:
        if not replan_every > 0:
            raise ValueError(f"replan_every must be > 0 seconds, got {replan_every!r}")
        if isinstance(iters, bool) or not isinstance(iters, int) or iters < 0:
            raise ValueError(f"iters must be an integer >= 0, got {iters!r}")
        if mode not in ("P1", "P2", "P3"):
            raise ValueError(f"mode must be P1, P2 or P3 (the model re-planned in), got {mode!r}")
        if plan is not None and order is not None and order != plan.order:
            if order < plan.order:
                raise ValueError(f"order {order} is below the plan's order {plan.order}: re-plan at order >= {plan.order}")
            plan = plan.elevate(order - plan.order)  # the same curve at the higher order (exact)
        self.plan = plan
        self.replan_every, self.iters, self.mode = float(replan_every), iters, mode
        self.order = order if order is not None else (plan.order if plan is not None else 15)
        self.lr = lr
        self.lr_final = lr if lr_final is None else lr_final
        self.objective, self.w_attackers, self.w_defenders = objective, w_attackers, w_defenders
        self.min_horizon = float(min_horizon)
        self.tracker = PlanTracker(plan, omega=omega, check_start=check_start)
        self.stats: list[dict[str, Any]] = []

    # -- controller interface ------------------------------------------------------------------
    def reset(self, sim: Simulator) -> None:
        self.scenario = sim.scenario
        self._dt = sim.dt
        self._every = max(1, round(self.replan_every / sim.dt))
        self._n_steps = sim.n_steps
        self.tracker.reset(sim)
        self.stats = []
        if self.plan is None:
            self._initial_guess(sim.state)

    def __call__(self, state: SimState) -> torch.Tensor:
        k = int(state.step[0])
        due = k % self._every == 0 and (k > 0 or self.plan is None)
        if due and (self._n_steps - k) * self._dt >= self.min_horizon and bool(state.hvu_q.detach().gt(0).any()):
            self.replan(state)
        return self.tracker(state)

    # -- re-planning ---------------------------------------------------------------------------
    def _objective(self, state: SimState) -> TrajectoryObjective:
        return TrajectoryObjective.from_state(self.scenario, state, self.mode, self.order, dtype=state.defender_pos.dtype,
                                              w_attackers=self.w_attackers, w_defenders=self.w_defenders,
                                              objective=self.objective, shared=False)

    def _initial_guess(self, state: SimState) -> None:
        """Each engagement's best heuristic rest-to-rest plan (one batched rollout per guess)."""
        t0 = time.perf_counter()
        obj = self._objective(state)
        x0, _ = best_guess(obj)
        self.tracker.set_plans(obj.control_points(x0), 0.0)
        self.stats.append(dict(t=0.0, kind="initial_guess", wall_s=time.perf_counter() - t0, batch=obj.batch_size,
                               rollouts=obj.n_evals))

    def replan(self, state: SimState) -> None:
        """Re-optimise every engagement's rest of plan from ``state`` (one batched optimisation)."""
        t0 = time.perf_counter()
        t_r = float(state.step[0]) * self._dt
        obj = self._objective(state)
        old = self.tracker.control_points.detach().double().cpu().numpy()  # (B, M, n_old + 1, 3)
        tau = (t_r - self.tracker.t_start) / (self.scenario.t_final - self.tracker.t_start)
        warm = subdivide(old, min(max(tau, 0.0), 1.0), axis=-2)  # the rest of the plan, same order
        x0 = obj.projection(warm[..., 2:, :])
        j0, _, info0 = obj.evaluate(x0)
        st = adam_iterations(obj, AdamState.start(x0, j0, info0), self.iters, self.lr, self.lr_final)
        self.tracker.set_plans(obj.control_points(st.best_x), t_r)
        self.stats.append(dict(t=t_r, kind="replan", wall_s=time.perf_counter() - t0, batch=obj.batch_size,
                               rollouts=obj.n_evals, improved=float(np.mean(st.best_loss < j0 - 1e-9)),
                               objective_before=float(np.mean(j0)), objective_after=float(np.mean(st.best_loss))))

    def cost_summary(self) -> dict[str, float]:
        """Re-plan compute of the last run: total wall seconds, per engagement, number of re-plans."""
        wall = float(sum(s["wall_s"] for s in self.stats))
        b = max([s["batch"] for s in self.stats], default=1)
        return dict(replans=sum(s["kind"] == "replan" for s in self.stats), replan_wall_s=wall,
                    replan_s_per_engagement=wall / b)
