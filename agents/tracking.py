"""Closed-loop tracking of Bernstein plans: the plan's feed-forward plus a feedback correction.

:class:`PlanTracker` is a feedback controller (``state -> u``) that follows a plan of defender
positions s*(t) given as Bernstein control points::

    u_k = clip( a_ff,k + kp (s*(t_k) - s_k) + kd (w*(t_k) - w_k), +-u_max )

with the feed-forward a_ff,k = (w*(t_{k+1}) - w*(t_k)) / dt, the plan's mean acceleration over
the step (a mean of a(t) over [t_k, t_{k+1}], so inside the box whenever the plan's acceleration
control points are: the convex hull property). A double integrator driven by it from the plan's
initial state has w_k = w*(t_k) exactly and s_k within the trapezoid rule's O(dt^2) of s*(t_k);
the feedback removes that drift and, more to the point, any deviation (a perturbed start, a
re-planned plan). Where nothing deviates the rollout is the open-loop
:class:`~agents.trajectory.TrajectoryController`'s (tests/agents/test_tracking.py states the
tolerance).

Plans are per engagement: (B, M, n + 1, 3) control points on [t_start, t_final]; one plan given
at construction (a :class:`BernsteinTrajectory` from ``swarm optimize``) is shared by the batch.
:meth:`set_plans` replaces the plans from a time on (the receding-horizon controller,
:mod:`agents.mpc`, does that at every re-plan). Dead defenders (P0, P3) stop whatever the plan
says (the simulator's rule).
"""

from __future__ import annotations

import numpy as np
import torch

from swarm_env import SimState, Simulator

from .bernstein import BernsteinTrajectory, basis, basis_derivative

__all__ = ["PlanTracker"]


class PlanTracker:
    """Follow Bernstein plans with feedback (module docstring).

    Args:
        plan: a :class:`BernsteinTrajectory` on [0, t_f] shared by every engagement, or None
            (then :meth:`set_plans` must be called after :meth:`reset`).
        omega: bandwidth of the feedback (rad/s): kp = omega^2, kd = 2 omega (critically damped).
        check_start: on reset, require the defenders to start within 1e-3 of the plan's first
            point (a plan made for another layout is meaningless from this one); False tracks
            from wherever they are, the feedback pulling them onto the plan.
    """

    open_loop = False
    name = "plan"

    def __init__(self, plan: BernsteinTrajectory | None = None, omega: float = 1.0, check_start: bool = True) -> None:
        if not (omega > 0 and np.isfinite(omega)):
            raise ValueError(f"omega must be a positive number (rad/s), got {omega!r}")
        self.plan = plan
        self.kp, self.kd = omega * omega, 2.0 * omega
        self.check_start = check_start
        self._cp: torch.Tensor | None = None  # (B, M, n + 1, 3)
        self._t0 = 0.0
        self._span = 1.0
        self._grid: tuple[torch.Tensor, torch.Tensor] | None = None  # basis rows of the plan at every step

    def reset(self, sim: Simulator) -> None:
        self._dt, self._t_final = sim.dt, sim.scenario.t_final
        self._u_max = sim.scenario.defender_max_accel
        self._dtype, self._device = sim.dtype, sim.device
        self._n_steps = sim.n_steps
        self._cp, self._grid = None, None
        if self.plan is None:
            return
        tr = self.plan
        if abs(tr.t_final - sim.scenario.t_final) > 1e-9:
            raise ValueError(f"plan t_final = {tr.t_final} differs from the scenario's t_final = {sim.scenario.t_final}")
        if tr.n_defenders != sim.n_defenders:
            raise ValueError(f"plan has {tr.n_defenders} defenders, the scenario {sim.n_defenders}")
        if self.check_start and sim._state is not None:
            gap = float((sim.state.defender_pos.detach().double().cpu() - tr.initial_position).abs().max())
            if gap > 1e-3:
                raise ValueError(
                    f"the defenders start {gap:.3g} away from the plan's first point: reset the simulator with the "
                    "layout the plan was optimised for (its meta 'layout_seed'), or track with check_start=False"
                )
        cp = tr.control_points.to(dtype=sim.dtype, device=sim.device)
        self.set_plans(cp[None].expand(sim.batch_size, -1, -1, -1), 0.0)

    def set_plans(self, control_points: torch.Tensor | np.ndarray, t_start: float) -> None:
        """Plans (B, M, n + 1, 3) on [t_start, t_final] for every engagement, from now on."""
        cp = torch.as_tensor(control_points, dtype=self._dtype, device=self._device)
        if cp.dim() != 4 or cp.shape[-1] != 3:
            raise ValueError(f"control_points: expected (B, M, n + 1, 3), got {tuple(cp.shape)}")
        if not t_start < self._t_final:
            raise ValueError(f"t_start = {t_start} must lie before t_final = {self._t_final}")
        self._cp, self._grid = cp, None
        self._t0, self._span = float(t_start), self._t_final - float(t_start)

    @property
    def control_points(self) -> torch.Tensor:
        if self._cp is None:
            raise RuntimeError("PlanTracker has no plan: reset(sim) with a plan, or set_plans()")
        return self._cp

    @property
    def t_start(self) -> float:
        return self._t0

    def _step_rows(self, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The position basis row at step k and the velocity rows at steps k and k + 1.

        Built once per plan for every step of the engagement (one vectorised basis evaluation
        instead of three per step: the basis recursion is ~n^2 / 2 small array operations); a
        row is the same whichever step it is read at.
        """
        if self._grid is None:
            t = np.arange(self._n_steps + 2) * self._dt  # the times k dt of __call__
            self._grid = (self._rows(t, 0), self._rows(t, 1))
        pos, vel = self._grid
        if k + 1 >= pos.shape[0]:  # past the engagement's last step (a longer rollout): evaluate directly
            t = np.array([k * self._dt, (k + 1) * self._dt])
            return self._rows(t[:1], 0)[0], self._rows(t, 1)
        return pos[k], vel[k : k + 2]

    def _rows(self, t: np.ndarray, k: int) -> torch.Tensor:
        n = self._cp.shape[2] - 1
        tau = np.clip((t - self._t0) / self._span, 0.0, 1.0)
        m = basis(n, tau) if k == 0 else basis_derivative(n, tau, k, self._span)
        return torch.as_tensor(m, dtype=self._dtype, device=self._device)

    def targets(self, t: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Planned positions and velocities (B, M, 3) at time t."""
        b0, b1 = self._rows(np.array([t]), 0)[0], self._rows(np.array([t]), 1)[0]
        cp = self.control_points
        return _combine(b0, cp), _combine(b1, cp)

    def __call__(self, state: SimState) -> torch.Tensor:
        cp = self.control_points
        steps = state.step
        if bool((steps != steps[0]).any()):
            raise ValueError("PlanTracker: every engagement must be at the same step (one evaluation batch)")
        pos_b, vel_b = self._step_rows(int(steps[0]))  # (n+1,), (2, n+1)
        s_star = _combine(pos_b, cp)
        w_now, w_next = _combine(vel_b[0], cp), _combine(vel_b[1], cp)
        a_ff = (w_next - w_now) / self._dt
        u = a_ff + self.kp * (s_star - state.defender_pos) + self.kd * (w_now - state.defender_vel)
        return u.clamp(-self._u_max, self._u_max)


def _combine(weights: torch.Tensor, cp: torch.Tensor) -> torch.Tensor:
    """sum_j weights_j cp[b, m, j] as a plain product and sum, (B, M, 3).

    Not einsum: a matrix product may round differently in different rows of a batch, and equal
    plans must give bit-equal controls (the receding-horizon controller plans identical P0
    realisations once, which needs their states to stay identical).
    """
    return (cp * weights[:, None]).sum(-2)
