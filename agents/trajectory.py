"""A controller that makes the defenders follow prescribed open-loop trajectories (every mode).

:class:`TrajectoryController` is ``open_loop``: each call returns the prescribed defender
positions at t_{k+1}; :meth:`swarm_env.Simulator.rollout` steps with them. In P0 (and P3) the
simulator keeps dead (dropped) defenders where they died whatever the prescription says.

The positions may carry autograd history (the optimiser builds them from its free control
points): the grid is split with ``unbind`` once, so the backward pass of the per-step lookups
is one stack instead of one full-size scatter per step.
"""

from __future__ import annotations

import torch

from swarm_env import SimState, Simulator

from .bernstein import BernsteinTrajectory

__all__ = ["TrajectoryController"]


class TrajectoryController:
    """Follow a :class:`BernsteinTrajectory` (or any position grid) in the simulator.

    Args:
        trajectory: a :class:`BernsteinTrajectory` (evaluated on the simulator's grid at
            :meth:`reset`), or a tensor (T+1, M, 3) / (T+1, B, M, 3) of positions on the grid.
        check_start: on reset, require the simulator's defenders to start at the trajectory's
            first point (tolerance 1e-3): a trajectory optimised for one layout is meaningless from
            another, and the first step would otherwise teleport the defenders.
    """

    open_loop = True
    name = "trajectory"

    def __init__(self, trajectory: BernsteinTrajectory | torch.Tensor, check_start: bool = True) -> None:
        self.trajectory = trajectory
        self.check_start = check_start
        self._rows: tuple[torch.Tensor, ...] | None = None
        if isinstance(trajectory, torch.Tensor):
            self._set_grid(trajectory)

    def _set_grid(self, grid: torch.Tensor) -> None:
        if grid.dim() not in (3, 4) or grid.shape[-1] != 3:
            raise ValueError(f"trajectory grid: expected (T+1, M, 3) or (T+1, B, M, 3), got {tuple(grid.shape)}")
        self._grid = grid
        self._rows = grid.unbind(0)

    def reset(self, sim: Simulator) -> None:
        if isinstance(self.trajectory, BernsteinTrajectory):
            tr = self.trajectory
            if abs(tr.t_final - sim.scenario.t_final) > 1e-9:
                raise ValueError(f"trajectory t_final = {tr.t_final} differs from the scenario's t_final = {sim.scenario.t_final}")
            if tr.n_defenders != sim.n_defenders:
                raise ValueError(f"trajectory has {tr.n_defenders} defenders, the scenario {sim.n_defenders}")
            self._set_grid(tr.on_grid(sim.dt, sim.n_steps).to(device=sim.device, dtype=sim.dtype))
        if self._rows is None:
            raise RuntimeError("TrajectoryController has no grid")
        if len(self._rows) < sim.n_steps + 1:
            raise ValueError(f"trajectory grid has {len(self._rows) - 1} steps, the scenario {sim.n_steps}")
        if self.check_start and sim._state is not None:
            first = self._rows[0].detach().to(sim.dtype)
            gap = float((sim.state.defender_pos.detach() - first).abs().max())
            if gap > 1e-3:
                raise ValueError(
                    f"the defenders start {gap:.3g} away from the trajectory's first point: reset the simulator "
                    "with the layout the trajectory was optimised for (its meta 'layout_seed')"
                )

    def __call__(self, state: SimState) -> torch.Tensor:
        if self._rows is None:
            raise RuntimeError("TrajectoryController called before reset(sim)")
        steps = state.step
        k = int(steps[0]) + 1
        b = state.defender_pos.shape[0]
        if bool((steps != steps[0]).any()):  # engagements at different times: gather per engagement
            idx = (steps + 1).clamp(max=len(self._rows) - 1)
            g = self._grid
            return g[idx] if g.dim() == 3 else g[idx, torch.arange(b)]
        row = self._rows[min(k, len(self._rows) - 1)]
        return row.expand(b, -1, -1) if row.dim() == 2 else row
