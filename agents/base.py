"""The one controller interface every decision maker implements.

A controller maps the batched simulator state to defender accelerations ``(B, M, 3)``:

    class MyController:
        def reset(self, sim: Simulator) -> None: ...       # optional: after every sim.reset()
        def __call__(self, state: SimState) -> torch.Tensor: ...

An open-loop controller sets ``open_loop = True`` and returns the defender positions at
t_{k+1} instead (see :data:`swarm_env.sim.simulator.Controller`). Evaluation code never needs to know
which kind it holds: it calls ``sim.rollout(controller)``.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch

from swarm_env import SimState, Simulator

__all__ = ["Controller", "StationaryController"]


@runtime_checkable
class Controller(Protocol):
    def __call__(self, state: SimState) -> torch.Tensor: ...


class StationaryController:
    """Defenders hold their initial positions (u = 0): the paper's unoptimised baseline."""

    name = "stationary"
    open_loop = False

    def reset(self, sim: Simulator) -> None:  # nothing to prepare
        del sim

    def __call__(self, state: SimState) -> torch.Tensor:
        return torch.zeros_like(state.defender_pos)
