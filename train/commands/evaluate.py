"""``swarm evaluate``: batched Monte Carlo (P0) or deterministic evaluation of a controller.

``--controller`` is anything :func:`agents.registry.resolve_controller` understands: ``stationary``,
a trajectory file written by ``swarm optimize`` (``trajectory.npz``) or its run folder. For a
trajectory the layout it was optimised for (its ``layout_seed``) is used unless
``--layout-seed`` says otherwise. Writes ``evaluation.json`` and ``survival.png`` (and
``trajectories.png`` of realisation 0) into ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from agents.policy import SB3_ZIP_NOTE
from swarm_env import load_scenario

from ._args import positive_int
from .optimize import parse_overrides

NAME = "evaluate"
HELP = "evaluate a controller (stationary, trajectory file, ...) by P0 Monte Carlo or a deterministic model"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", required=True,
                   help=f"'stationary', a heuristic, a trajectory file / optimize run folder or a train run folder ({SB3_ZIP_NOTE})")
    p.add_argument("--scenario", default=None, help="scenario name or YAML path (default: the trajectory's)")
    p.add_argument("--mode", default="P0", choices=["P0", "P1", "P2", "P3"])
    p.add_argument("--runs", type=positive_int, default=200, help="realisations (one batch)")
    p.add_argument("--seed", type=int, default=0, help="seed of the P0 draws")
    p.add_argument("--layout-seed", type=int, default=None,
                   help="shared initial layout (default: the trajectory's, else 0); -1: one layout per run")
    p.add_argument("--set", action="append", metavar="FIELD=VALUE", help="scenario override (repeatable)")
    p.add_argument("--out", default=None, help="folder for evaluation.json and figures (default: print only)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")


def run(args: argparse.Namespace) -> int:
    import matplotlib.pyplot as plt
    import torch

    from agents.registry import resolve_controller
    from swarm_env.plots import plot_survival, plot_trajectories
    from train.evaluation import evaluate_controller, summary
    from train.runs import make_run_dir, write_json

    if args.threads:
        torch.set_num_threads(args.threads)
    ctrl = resolve_controller(args.controller, None)
    meta = getattr(getattr(ctrl, "trajectory", None), "meta", {}) or {}
    overrides = parse_overrides(args.set)
    if not overrides and meta.get("config", {}).get("overrides"):
        overrides = dict(meta["config"]["overrides"])
    scenario = args.scenario or meta.get("config", {}).get("scenario") or meta.get("scenario")
    if scenario is None:
        raise ValueError("--scenario is required for this controller")
    sc = load_scenario(scenario, **overrides)
    layout = args.layout_seed if args.layout_seed is not None else int(meta.get("layout_seed", 0))
    layout = None if layout < 0 else layout
    res = evaluate_controller(ctrl, sc, args.mode, args.runs, args.seed, layout, record_positions=args.out is not None)
    s = summary(res)
    s["controller"] = str(args.controller)
    h, a, d = s["hvu_survival"], s["attackers_destroyed"], s["defenders_lost"]
    print(f"{sc.name} {args.mode} ({s['runs']} run(s), {s['wall_s']:.1f} s): HVU survival {h['mean']:.3f} "
          f"[{h['lo']:.3f}, {h['hi']:.3f}], attackers destroyed {a['mean']:.1f} [{a['lo']:.1f}, {a['hi']:.1f}] "
          f"of {sc.n_attackers}, defenders lost {d['mean']:.1f} [{d['lo']:.1f}, {d['hi']:.1f}] of {sc.n_defenders}")
    if args.out:
        out = make_run_dir(args.out, {"evaluate": {k: v for k, v in vars(args).items() if k != "func"},
                                      "scenario": sc.to_dict()}, sys.argv, seed=args.seed)
        write_json(Path(out) / "evaluation.json", s)
        plot_survival({f"{args.controller} ({args.mode})": res["curves"]}, Path(out) / "survival.png",
                      title=f"{sc.name}: {args.mode}")
        p = res["positions"]
        fig, ax = plt.subplots(figsize=(6, 6))
        plot_trajectories(p["attacker_pos"], p["defender_pos"], p["attacker_q"], p["defender_q"], p["hvu_pos"], ax=ax,
                          title=f"{args.mode}, realisation 0")
        fig.tight_layout()
        fig.savefig(Path(out) / "trajectories.png", dpi=110)
        plt.close(fig)
    return 0
