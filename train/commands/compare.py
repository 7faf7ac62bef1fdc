"""``swarm compare --config configs/experiments/NAME.yaml [--set key=value ...] --out DIR``.

Builds (or reuses) every controller of the config — heuristics, Bernstein optimisations,
trained policies — and evaluates all of them on the same P0 draws and layout; writes
``comparison.md``, ``comparison.json`` and ``comparison.png``. See :mod:`train.compare`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from agents.policy import SB3_ZIP_NOTE

NAME = "compare"
HELP = "Compare heuristics, Bernstein optimisations and learned policies under the same P0 Monte Carlo."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="comparison config: a name in configs/experiments/ or a YAML path "
                   f"(learned policies: {SB3_ZIP_NOTE})")
    p.add_argument("--set", dest="overrides", action="append", metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--out", help="output folder (default runs/compare/NAME); reused artefacts are kept")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (default 1: on a busy 2-core machine more threads stall)")


def run(args: argparse.Namespace) -> int:
    import torch

    from ..compare import load_compare_config, run_comparison

    torch.set_num_threads(max(1, args.threads))
    cfg = load_compare_config(args.config, args.overrides)
    out = Path(args.out) if args.out else Path("runs") / "compare" / cfg.name
    run_comparison(cfg, out)
    print(f"wrote {out / 'comparison.md'}, {out / 'comparison.json'} and {out / 'comparison.png'}")
    return 0
