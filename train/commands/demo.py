"""``swarm demo``: the whole pipeline on the embedded default scenario, on a small budget.

Stages (each writes its own run folder under ``--out``):

1. ``simulate``: stationary defenders on ``small_20v5`` in all four modes from one layout
   (P0 over 200 realisations), survival figure and JSON.
2. ``optimize``: Bernstein trajectories under P2 with exact gradients (small budget), their
   figures, then ``evaluate`` of them in P0.
3. ``compare``: stationary, both heuristics, the Bernstein optimisation (P2) and a PPO policy
   trained briefly (shared layout), all on the same P0 draws: table, JSON and bar plot.

Each stage is the same call a user would type (printed before it runs and written to the stage's
``command.txt``), so the demo shows exactly the commands of the README; the budgets are small (``--budget`` scales them), so the learned policy and the
optimisation are far from converged here: the shipped configs are the real budgets.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ._args import add_no_progress, add_threads, finite_float, positive_int

NAME = "demo"
HELP = "Run the pipeline on the embedded default scenario (small_20v5) on a small budget."

DEFAULT_SCENARIO = "small_20v5"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", help="output folder")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario (default: the embedded small_20v5)")
    p.add_argument("--runs", type=positive_int, default=200, help="P0 realisations")
    p.add_argument("--budget", type=finite_float, default=1.0, help="scale of the optimisation and training budgets")
    add_threads(p)
    add_no_progress(p)


def stages(args: argparse.Namespace) -> list[tuple[str, list[str]]]:
    out = Path(args.out)
    iters = max(2, round(20 * args.budget))
    steps = max(20_480, round(300_000 * args.budget))
    common = ["--threads", str(args.threads), *(["--no-progress"] if args.no_progress else [])]
    return [
        ("simulate", ["simulate", "--scenario", args.scenario, "--mode", "all", "--runs", str(args.runs),
                      "--out", str(out / "simulate"), *common]),
        ("optimize", ["optimize", "--scenario", args.scenario, "--mode", "P2", "--order", "12", "--iters", str(iters),
                      "--out", str(out / "optimize"), *common]),
        ("evaluate", ["evaluate", "--controller", str(out / "optimize"), "--scenario", args.scenario, "--mode", "P0",
                      "--runs", str(args.runs), "--out", str(out / "evaluate"), *common]),
        ("compare", ["compare", "--config", "compare_small", "--out", str(out / "compare"), "--threads", str(args.threads),
                     "--set", f"runs={args.runs}", "--set", f"scenario={args.scenario}",
                     "--set", "controllers=" + _demo_controllers(out / "optimize"),
                     "--set", f"optimize_defaults={{iters: {iters}, order: 12}}",
                     "--set", f"train_set=[total_timesteps={steps}, eval.freq=0, checkpoint.freq=0]"]),
    ]


def _demo_controllers(trajectory: Path) -> str:
    """The demo's comparison: the Bernstein entry is the trajectory of the optimize stage."""
    return ("[{label: stationary, spec: stationary}, {label: greedy pursuit, spec: greedy}, "
            f"{{label: screen, spec: screen}}, {{label: Bernstein (P2), spec: '{trajectory}'}}, "
            "{label: PPO shared, train: {config: ppo_shared_small}}]")


def run(args: argparse.Namespace) -> int:
    from ..cli import main

    t0 = time.perf_counter()
    for name, argv in stages(args):
        print(f"\n=== demo stage {name}: swarm {' '.join(argv)}", flush=True)
        rc = main(argv)
        if rc == 130:  # Ctrl-C: the stage has said so in one line
            return rc
        if rc:
            print(f"demo stage {name} failed with exit code {rc}")
            return rc
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s; results under {args.out}")
    return 0
