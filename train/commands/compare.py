"""``swarm compare --config configs/experiments/NAME.yaml [--set key=value ...] --out DIR``.

Builds (or reuses) every controller of the config — heuristics, Bernstein optimisations,
trained policies — and evaluates all of them on the same P0 draws and layout; writes
``comparison.md``, ``comparison.json`` and ``comparison.png``. See :mod:`train.compare`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._args import SB3_ZIP_NOTE, add_no_progress, add_set, add_threads

NAME = "compare"
HELP = "Compare heuristics, Bernstein optimisations and learned policies under the same P0 Monte Carlo."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="comparison config: a name in configs/experiments/ or a YAML path "
                   f"(learned policies: {SB3_ZIP_NOTE})")
    add_set(p, "config key, dotted for sections")
    p.add_argument("--out", help="output folder (default runs/compare/NAME); reused artefacts are kept")
    add_threads(p)
    add_no_progress(p)


def run(args: argparse.Namespace) -> int:
    import torch

    from ..compare import load_compare_config, run_comparison

    torch.set_num_threads(args.threads)
    cfg = load_compare_config(args.config, args.overrides)
    out = Path(args.out) if args.out else Path("runs") / "compare" / cfg.name
    run_comparison(cfg, out, progress=not args.no_progress)
    print(f"wrote {out / 'comparison.md'}, {out / 'comparison.json'} and {out / 'comparison.png'}")
    return 0
