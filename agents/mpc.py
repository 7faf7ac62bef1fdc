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
  on the batch: every engagement of the evaluation batch re-plans in one batched optimisation
  (``iters`` gradient rollouts and one forward: the warm start is scored by the first of them),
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
        iters: projected-Adam iterations per re-plan. The defaults (every 5 s, one iteration, a
            20 s window) are the cheapest setting that met the small_20v5 goal in the README's
            table; more iterations against a short window did worse in P0 (they exploit the
            window's myopia), a window to t_f did best and costs ~5x.
        mode: the model re-planned in ("P2" default, "P1", "P3").
        order: Bernstein order of the re-planned rest (default: the plan's, else 15).
        lr, lr_final: Adam's step, in position units (cosine decay over ``iters``).
        objective, w_attackers, w_defenders: as :class:`agents.optimizer.TrajectoryObjective`.
        window: prediction horizon in seconds (the objective looks this far ahead; the plan
            still spans the rest of the engagement); None: to t_final.
        min_horizon: no re-plan when less than this many seconds remain.
        omega: bandwidth of the tracking feedback (:class:`PlanTracker`).
        check_start: as :class:`PlanTracker` (False: a plan from another layout is tracked from
            wherever the defenders start).
        max_batch: at most this many engagements per batched optimisation (the backward pass of
            a paper_50v50 window holds ~80 MB per engagement).
    """

    open_loop = False
    name = "mpc"

    def __init__(self, plan: BernsteinTrajectory | None = None, replan_every: float = 5.0, iters: int = 1,
                 mode: str = "P2", order: int | None = None, lr: float = 0.3, lr_final: float | None = None,
                 objective: str = "log_hazard", w_attackers: float | None = None, w_defenders: float = 0.0,
                 window: float | None = 20.0, min_horizon: float = 2.0, omega: float = 1.0,
                 check_start: bool = True, max_batch: int = 64) -> None:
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
        if isinstance(max_batch, bool) or not isinstance(max_batch, int) or max_batch < 1:
            raise ValueError(f"max_batch must be a positive integer, got {max_batch!r}")
        self.max_batch = max_batch
        self.window = None if window is None else float(window)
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
    def _objective(self, state: SimState, window: float | None = None) -> TrajectoryObjective:
        return TrajectoryObjective.from_state(self.scenario, state, self.mode, self.order, dtype=state.defender_pos.dtype,
                                              w_attackers=self.w_attackers, w_defenders=self.w_defenders,
                                              objective=self.objective, shared=False, window=window)

    def _initial_guess(self, state: SimState) -> None:
        """Each engagement's best heuristic rest-to-rest plan (one batched rollout per guess)."""
        t0 = time.perf_counter()
        # one problem per distinct initial state (all P0 realisations of a layout start alike)
        reps, inverse, _ = _distinct_states(state)
        if not len(reps):  # nothing to decide anywhere: plan every engagement (its guess is never used)
            reps, inverse = np.arange(state.step.shape[0]), np.arange(state.step.shape[0])
        obj = self._objective(state.index(torch.as_tensor(reps)))
        x0, _ = best_guess(obj)
        planned = obj.control_points(x0)  # (G, M, n + 1, 3)
        self.tracker.set_plans(planned[inverse], 0.0)
        self.stats.append(dict(t=0.0, kind="initial_guess", wall_s=time.perf_counter() - t0,
                               batch=state.step.shape[0], planned=len(reps), rollouts=obj.n_evals))

    def replan(self, state: SimState) -> None:
        """Re-optimise every engagement's rest of plan from ``state`` (one batched optimisation).

        Engagements in the same state (the same layout with the same agents destroyed so far:
        every P0 realisation before the first loss) are planned once: one representative per
        distinct state, the plan shared by the group. Engagements whose HVU is destroyed or
        whose attackers are all gone keep their plan (nothing is left to decide).
        """
        t0 = time.perf_counter()
        t_r = float(state.step[0]) * self._dt
        old = self.tracker.control_points.detach().double().cpu().numpy()  # (B, M, n + 1, 3)
        tau = (t_r - self.tracker.t_start) / (self.scenario.t_final - self.tracker.t_start)
        warm = subdivide(old, min(max(tau, 0.0), 1.0), axis=-2)  # the rest of every plan, same order
        reps, inverse, live = _distinct_states(state)
        new = warm.copy()
        info: dict[str, Any] = dict(t=t_r, kind="replan", batch=state.step.shape[0], planned=len(reps))
        if len(reps):
            # the problems are independent: optimised in chunks of at most max_batch (memory of the
            # backward pass), which changes nothing but the peak memory
            parts, before, after, improved, rollouts = [], [], [], [], 0
            for lo in range(0, len(reps), self.max_batch):
                chunk = reps[lo : lo + self.max_batch]
                obj = self._objective(state.index(torch.as_tensor(chunk)), self.window)
                x0 = obj.projection(warm[chunk][..., 2:, :])
                # the warm start's J comes from the loop's first evaluation (its gradient rollout, or
                # the final one when iters = 0), offered before any step: no rollout of its own
                seen: list[np.ndarray] = []
                start = AdamState.start(x0, np.full(len(chunk), np.inf), [{}] * len(chunk))
                st = adam_iterations(obj, start, self.iters, self.lr, self.lr_final,
                                     inspect=lambda it, x, losses, infos, seen=seen: seen.append(losses))
                j0 = seen[0]
                parts.append(obj.control_points(st.best_x))  # (G_chunk, M, n + 1, 3)
                before.append(j0)
                after.append(st.best_loss)
                improved.append(st.best_loss < j0 - 1e-9)
                rollouts += obj.n_evals
            planned = np.concatenate(parts)
            new[live] = planned[inverse[live]]
            info.update(rollouts=rollouts, improved=float(np.mean(np.concatenate(improved))),
                        objective_before=float(np.mean(np.concatenate(before))),
                        objective_after=float(np.mean(np.concatenate(after))))
        # a kept plan continues from the measured state too: its first two points are re-fixed
        pos = state.defender_pos.detach().double().cpu().numpy()
        vel = state.defender_vel.detach().double().cpu().numpy()
        new[:, :, 0], new[:, :, 1] = pos, pos + vel * ((self.scenario.t_final - t_r) / self.order)
        self.tracker.set_plans(new, t_r)
        info["wall_s"] = time.perf_counter() - t0
        self.stats.append(info)

    def cost_summary(self) -> dict[str, float]:
        """Re-plan compute of the last run: total wall seconds, per engagement, number of re-plans."""
        wall = float(sum(s["wall_s"] for s in self.stats))
        b = max([s["batch"] for s in self.stats], default=1)
        return dict(replans=sum(s["kind"] == "replan" for s in self.stats), replan_wall_s=wall,
                    replan_s_per_engagement=wall / b)


def _distinct_states(state: SimState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One representative per distinct engagement state, among engagements with something to decide.

    Returns ``(reps, inverse, live)``: indices of the representatives, each engagement's group
    (index into ``reps``; meaningless where not ``live``) and the mask of engagements with a
    living HVU and at least one living attacker. Two engagements are in one group when their
    alive flags and every position and velocity are equal (exactly: the same layout with the same
    agents destroyed so far, e.g. every P0 realisation before its first loss, or every draw of one
    held-out layout at t = 0).
    """
    alive_a = state.attacker_alive & (state.attacker_q > 0)
    live = ((state.hvu_q > 0) & alive_a.any(-1)).cpu().numpy()
    b = live.shape[0]
    inverse = np.zeros(b, dtype=np.int64)
    idx = np.flatnonzero(live)
    if not idx.size:
        return idx, inverse, live
    sel = torch.as_tensor(idx, device=state.attacker_pos.device)
    flags = torch.cat([alive_a, state.defender_alive & (state.defender_q > 0)], 1)[sel]
    key = torch.cat([flags.to(torch.float64), *(getattr(state, f).detach()[sel].reshape(idx.size, -1).double()
                                               for f in ("attacker_pos", "attacker_vel", "defender_pos", "defender_vel"))], 1)
    _, inv = torch.unique(key, dim=0, return_inverse=True)
    inv = inv.cpu().numpy()
    first = np.full(inv.max() + 1, idx.size)
    np.minimum.at(first, inv, np.arange(idx.size))  # each group's first member
    order = np.argsort(first, kind="stable")  # groups numbered by their first member, in batch order
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    inverse[idx] = rank[inv]
    return idx[first[order]], inverse, live
