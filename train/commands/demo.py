"""``swarm demo``: the whole pipeline on the embedded default scenario, on a small budget.

Stages (each writes its own run folder under ``--out``):

1. ``simulate``: stationary defenders on ``small_20v5`` in all four modes from one layout
   (P0 over 200 realisations), survival figure and JSON.

Further stages (optimise, train, compare) are appended as they land; each is the same call
a user would type, so the demo shows exactly the commands of the README.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

NAME = "demo"
HELP = "Run the pipeline on the embedded default scenario (small_20v5) on a small budget."

DEFAULT_SCENARIO = "small_20v5"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    p.add_argument("--scenario", default=DEFAULT_SCENARIO, help="scenario (default: the embedded small_20v5)")
    p.add_argument("--runs", type=int, default=200, help="P0 realisations")


def stages(args: argparse.Namespace) -> list[tuple[str, list[str]]]:
    out = Path(args.out)
    return [
        ("simulate", ["simulate", "--scenario", args.scenario, "--mode", "all", "--runs", str(args.runs),
                      "--out", str(out / "simulate")]),
    ]


def run(args: argparse.Namespace) -> int:
    from ..cli import main

    t0 = time.perf_counter()
    for name, argv in stages(args):
        print(f"\n=== demo stage {name}: swarm {' '.join(argv)}", flush=True)
        rc = main(argv)
        if rc:
            print(f"demo stage {name} failed with exit code {rc}")
            return rc
    print(f"\ndemo finished in {time.perf_counter() - t0:.0f} s; results under {args.out}")
    return 0
