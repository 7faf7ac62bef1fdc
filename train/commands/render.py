"""``swarm render``: write an animation (GIF, or MP4 with an mp4 writer) of one engagement.

Example::

    swarm render --scenario small_20v5 --mode P2 --controller stationary --out episode.gif
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import torch

NAME = "render"
HELP = "Write an animation (.gif, or .mp4 when an mp4 writer is installed) of one engagement under a controller."


class RandomController:
    """Uniform random accelerations in [-u_max, u_max], from its own seeded generator."""

    name = "random"
    open_loop = False

    def __init__(self, seed: int = 0) -> None:
        self.seed = seed
        self._gen = torch.Generator().manual_seed(seed)
        self._u_max = 1.0

    def reset(self, sim: Any) -> None:
        self._gen = torch.Generator().manual_seed(self.seed)
        self._u_max = float(sim.scenario.defender_max_accel)

    def __call__(self, state: Any) -> torch.Tensor:
        shape = state.defender_pos.shape
        u = torch.rand(shape, generator=self._gen, dtype=torch.float64) * 2.0 - 1.0
        return (u * self._u_max).to(state.defender_pos.dtype)


def resolve_controller(name: str, seed: int = 0) -> Any:
    """A controller by name: ``agents.resolve_controller`` when the project has it, else built-ins."""
    import agents
    from agents.base import StationaryController

    builtin = {"stationary": StationaryController, "random": lambda: RandomController(seed)}
    resolver = getattr(agents, "resolve_controller", None)
    if resolver is not None:
        try:
            return resolver(name)
        except (LookupError, ValueError) as exc:
            if name not in builtin:
                raise ValueError(f"unknown controller {name!r}: {exc}") from None
    if name not in builtin:
        raise ValueError(f"unknown controller {name!r}: choose one of {sorted(builtin)}")
    return builtin[name]()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="small_20v5", help="scenario name or YAML path (default small_20v5)")
    parser.add_argument("--mode", default=None, choices=["P0", "P1", "P2", "P3"], help="mode (default the scenario's)")
    parser.add_argument("--controller", default="stationary", help="controller name (stationary, random, ...)")
    parser.add_argument("--seed", type=int, default=0, help="engagement seed (layout and P0 draws)")
    parser.add_argument("--out", default="episode.gif", help="output file: .gif, or .mp4 with imageio-ffmpeg / av")
    parser.add_argument("--fps", type=float, default=10.0, help="frames per second of the animation")
    parser.add_argument("--frame-every", type=int, default=10, help="physics steps between frames (default 10 = 0.5 s)")
    parser.add_argument("--t-final", type=float, default=None, help="override the scenario's t_final")
    parser.add_argument("--size", type=int, nargs=2, default=[360, 680], metavar=("H", "W"), help="frame size in pixels")


def run(args: argparse.Namespace) -> int:
    from swarm_env import Simulator, load_scenario
    from swarm_env.render import Renderer, write_animation

    if args.frame_every < 1:
        raise ValueError(f"--frame-every must be >= 1, got {args.frame_every}")
    overrides: dict[str, Any] = {}
    if args.mode is not None:
        overrides["mode"] = args.mode
    if args.t_final is not None:
        overrides["t_final"] = args.t_final
    sc = load_scenario(args.scenario, **overrides)
    controller = resolve_controller(args.controller, seed=args.seed)
    sim = Simulator(sc, batch_size=1, seed=[args.seed])
    state = sim.reset()
    if hasattr(controller, "reset"):
        controller.reset(sim)
    renderer = Renderer(sc, size=tuple(args.size))
    title = f"{sc.name}  {sc.mode}  {args.controller}"
    frames = [renderer(state, title=title)]
    open_loop = bool(getattr(controller, "open_loop", False))
    for k in range(1, sc.n_steps + 1):
        out = controller(state)
        state = sim.step(defender_pos=out) if open_loop else sim.step(out)
        if k % args.frame_every == 0 or k == sc.n_steps:
            frames.append(renderer(state, title=title))
    path = write_animation(frames, args.out, fps=args.fps)
    print(f"wrote {path} ({len(frames)} frames; HVU Q(t_f) = {float(state.hvu_q[0]):.4f})", file=sys.stdout)
    return 0
