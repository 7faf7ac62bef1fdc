"""``swarm render``: write an animation (GIF, or MP4 with an mp4 writer) or an interactive 3-D HTML
replay of one engagement.

Example::

    swarm render --scenario small_20v5 --mode P2 --controller stationary --out runs/episode.gif
    swarm render --scenario small_20v5 --mode P0 --controller greedy --out runs/replay.html

The format is ``--format`` or, without it, the suffix of ``--out``; it is checked (and the writer
looked up) before anything is simulated. The HTML replay (:mod:`swarm_env.viz.replay`) is one
self-contained file: the plotly.js bundle is embedded, so it opens without a network.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import sys
from pathlib import Path
from typing import Any

from ..limits import FIXED
from ._args import MODES, add_no_progress, add_threads, check_writable_file, int_range, positive_float, seed
from ._progress import step_bar
from .simulate import CONTROLLER_HELP

NAME = "render"
HELP = ("Write an animation (.gif, or .mp4 when an mp4 writer is installed) or an interactive 3-D HTML replay of one "
        "engagement under a controller.")
FORMATS = ("gif", "mp4", "html")
#: where an animation goes without --out (every default output is under runs/)
DEFAULT_OUT = "runs/render/episode.{fmt}"


def resolve_controller(name: str, seed: int = 0, scenario: Any = None) -> Any:
    """A controller from a spec (:func:`agents.resolve_controller`: names, trajectory files, run
    folders); ``random`` draws from ``seed``."""
    from agents import RandomController
    from agents import resolve_controller as agents_resolve

    ctrl = agents_resolve(name, scenario)
    if isinstance(ctrl, RandomController):
        ctrl.seed = seed
    return ctrl


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="small_20v5", help="scenario name or YAML path (default small_20v5)")
    parser.add_argument("--mode", default=None, choices=list(MODES), help="mode (default the scenario's)")
    parser.add_argument("--controller", default="stationary", help=CONTROLLER_HELP)
    parser.add_argument("--seed", type=seed, default=0, help="engagement seed (layout and P0 draws)")
    parser.add_argument("--out", default=None, help="output file: .gif, .mp4 (with imageio-ffmpeg / av) or .html "
                        f"(default {DEFAULT_OUT.format(fmt='<format>')})")
    parser.add_argument("--format", default=None, choices=FORMATS, help="output format (default: from the --out suffix, else gif)")
    parser.add_argument("--fps", type=positive_float, default=10.0,
                        help=f"frames per second of the animation (at most {FIXED['fps']})")
    parser.add_argument("--frame-every", type=int_range(1, FIXED["iters"], "frame_every"), default=10,
                        help="physics steps between frames (default 10 = 0.5 s)")
    parser.add_argument("--max-frames", type=int_range(2, FIXED["max_frames"], "max_frames"), default=150,
                        help=f"html: at most this many frames, 2 to {FIXED['max_frames']:,} (default 150)")
    parser.add_argument("--trail", type=int_range(0, FIXED["max_frames"], "trail"), default=6,
                        help="html: trails reach back this many frames (default 6)")
    parser.add_argument("--t-final", type=positive_float, default=None, help="override the scenario's t_final")
    parser.add_argument("--size", type=int_range(1, FIXED["frame_side"], "pixels"), nargs=2, default=[360, 680],
                        metavar=("H", "W"), help=f"gif / mp4: frame size in pixels, each at most {FIXED['frame_side']:,}")
    add_threads(parser)
    add_no_progress(parser)


def output_format(args: argparse.Namespace) -> tuple[str, Path]:
    """The format and output path of a call, checked before any simulation.

    Raises:
        ValueError: an unknown or contradicting suffix, or no writer installed for the format
            (the message says what to install).
    """
    out = Path(args.out) if args.out is not None else None
    suffix = out.suffix.lower().lstrip(".") if out is not None else ""
    fmt = args.format
    if fmt is None:
        if out is None:
            fmt = "gif"
        elif suffix in FORMATS:
            fmt = suffix
        else:
            raise ValueError(f"cannot tell the format of --out {args.out!r}: name a .gif, .mp4 or .html file, or give --format")
    elif out is not None and suffix != fmt:
        raise ValueError(f"--format {fmt} does not match --out {args.out!r}: name the file .{fmt}")
    if out is None:
        out = Path(DEFAULT_OUT.format(fmt=fmt))
    if fmt == "mp4":
        from swarm_env.viz.render import mp4_available

        if not mp4_available():
            raise ValueError("writing .mp4 needs an mp4 writer: pip install imageio-ffmpeg (or av); or use --format gif or html")
    elif fmt == "html" and importlib.util.find_spec("plotly") is None:
        raise ValueError("writing .html needs plotly: pip install 'plotly>=5'; or use --format gif")
    return fmt, out


def check_sizes(sc: Any, fmt: str, args: argparse.Namespace) -> None:
    """The frames of an animation (or the recorded positions of a replay) against this machine's memory,
    and ``--fps`` against its bound: one line, before anything is simulated."""
    from ..limits import check_count, check_memory, rollout_bytes

    check_count(f"--fps {args.fps:g}", math.ceil(args.fps), FIXED["fps"])
    if fmt == "html":
        check_memory(f"--scenario {args.scenario}", 1, rollout_bytes(sc, record_positions=True), "the recorded engagement")
        return
    h, w = args.size
    frames = sc.n_steps // args.frame_every + 2
    # each frame is held as an RGB array and, while it is drawn, as an RGBA image
    check_memory(f"--size {h} {w}", frames, 7.0 * h * w, f"{frames} frames of {h} x {w} pixels",
                 fixed=rollout_bytes(sc))


def run(args: argparse.Namespace) -> int:
    from swarm_env.sim.scenario import load_scenario

    fmt, out = output_format(args)
    check_writable_file(out, "--out")
    overrides: dict[str, Any] = {}
    if args.mode is not None:
        overrides["mode"] = args.mode
    if args.t_final is not None:
        overrides["t_final"] = args.t_final
    sc = load_scenario(args.scenario, **overrides)
    check_sizes(sc, fmt, args)

    import torch

    from swarm_env import Simulator

    torch.set_num_threads(args.threads)
    controller = resolve_controller(args.controller, seed=args.seed, scenario=sc)
    sim = Simulator(sc, batch_size=1, seed=[args.seed])
    state = sim.reset()
    if hasattr(controller, "reset"):
        controller.reset(sim)
    title = f"{sc.name}  {sc.mode}  {args.controller}"
    if fmt == "html":
        from swarm_env.viz.replay import write_replay

        with torch.no_grad():
            hist = sim.rollout(controller, record_positions=True)
        max_frames = min(args.max_frames, sc.n_steps // args.frame_every + 1)
        path = write_replay(hist, sc, out, title=title, max_frames=max(2, max_frames), trail=args.trail)
        state = hist.final
        what = f"{path.stat().st_size / 1e6:.1f} MB"
    else:
        path, n_frames = _write_frames(sim, state, controller, sc, args, out, title)
        state = sim.state
        what = f"{n_frames} frames"
    print(f"wrote {path} ({what}; HVU Q(t_f) = {float(state.hvu_q[0]):.4f})", file=sys.stdout)
    return 0


def _write_frames(sim: Any, state: Any, controller: Any, sc: Any, args: argparse.Namespace, out: Path,
                  title: str) -> tuple[Path, int]:
    """Step the engagement, drawing a frame every ``--frame-every`` steps; write the animation."""
    import torch

    from swarm_env.viz.render import Renderer, write_animation

    renderer = Renderer(sc, size=tuple(args.size))
    states = [_frame_state(state)]
    open_loop = bool(getattr(controller, "open_loop", False))
    with torch.no_grad(), step_bar(sc.n_steps, f"render {sc.name}", not args.no_progress) as bar:
        for k in range(1, sc.n_steps + 1):
            u = controller(state)
            state = sim.step(defender_pos=u) if open_loop else sim.step(u)
            bar.update(1)
            if k % args.frame_every == 0 or k == sc.n_steps:
                states.append(_frame_state(state))
    views = renderer.follow(states)  # a view per frame that follows the fight
    frames = [renderer(st, title=title, view=v) for st, v in zip(states, views)]
    return write_animation(frames, out, fps=args.fps), len(frames)


def _frame_state(state: Any) -> Any:
    """A copy of engagement 0's state as a frame needs it (the simulator reuses its tensors)."""
    import dataclasses

    import torch

    return dataclasses.replace(state, **{f.name: v[:1].clone() for f in dataclasses.fields(state)
                                         if isinstance(v := getattr(state, f.name), torch.Tensor) and v.ndim >= 1})
