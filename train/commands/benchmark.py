"""``swarm benchmark --suite NAME [--tasks ...] [--controllers ...] [--draws N] [--runs R] --out DIR``.

Every controller of a suite (``configs/suites/NAME.yaml``) on held-out draws of its tasks (task
distributions, :mod:`swarm_env.sim.tasks`), P0 runs per draw; writes ``leaderboard.md``,
``leaderboard.json`` and ``leaderboard.png`` and, as they complete, one result per (task,
controller, draw) under ``results/`` (run it again on the same ``--out`` to resume). Name the draws
with ``--param-seeds`` / ``--layout-seeds`` (seed lists or ranges, e.g. ``1000000-1000009``; a draw
is a pair, zipped). ``--calibrate TASK --field F --values a,b,c --calibrate-controller LABEL``
scans one field on training draws instead. See :mod:`train.benchmark`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ._args import add_no_progress, add_set, add_threads, positive_int

NAME = "benchmark"
HELP = "Leaderboard of every controller family on task distributions (held-out draws, P0), or --calibrate a task."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", required=True, help="suite: a name in configs/suites/ or a YAML path")
    add_set(p, "suite key (runs=..., draws=..., seed=...)")
    p.add_argument("--tasks", nargs="+", default=None, help="only these tasks of the suite")
    p.add_argument("--controllers", nargs="+", default=None, help="only these controller labels of the suite")
    p.add_argument("--draws", type=positive_int, default=None, help="held-out draws per task (default: the suite's)")
    p.add_argument("--runs", type=positive_int, default=None, help="P0 runs per draw (default: the suite's)")
    p.add_argument("--param-seeds", default=None, help="seeds of the drawn parameters, e.g. 1000000-1000009,1000020")
    p.add_argument("--layout-seeds", default=None, help="seeds of the drawn layouts (zipped with --param-seeds)")
    p.add_argument("--calibrate", metavar="TASK", default=None, help="scan --field of TASK on training draws instead")
    p.add_argument("--field", default=None, help="with --calibrate: a scenario field (lambda_d, ...) or a task field "
                   "(defenders, distance, ...)")
    p.add_argument("--values", default=None, help="with --calibrate: comma-separated values of --field")
    p.add_argument("--calibrate-controller", default=None, help="with --calibrate: the controller label to scan with")
    p.add_argument("--only-saved", action="store_true", help="evaluate nothing: the leaderboard of the results saved "
                   "in --out (rows with a missing draw are listed as not run)")
    p.add_argument("--out", help="output folder (default runs/benchmark/SUITE); saved results are reused")
    p.add_argument("--headline", metavar="README", default=None, help="also write the leaderboard's headline table "
                   "into this file's marked section (<!-- headline-comparison:start ... --> to :end -->), with "
                   "--headline-json the copy of leaderboard.json it is generated from (the maintainers' step: both "
                   "are tracked files)")
    p.add_argument("--headline-json", metavar="PATH", default=None, help="with --headline: where the leaderboard JSON "
                   "the headline names as its source is copied (e.g. docs/leaderboard_headline.json)")
    add_threads(p)
    add_no_progress(p)


def run(args: argparse.Namespace) -> int:
    import torch

    from swarm_env.sim.tasks import parse_seed_list

    from ..benchmark import calibrate, load_suite, run_benchmark

    torch.set_num_threads(args.threads)
    overrides = list(args.overrides or [])
    if args.draws is not None:
        overrides.append(f"draws={args.draws}")
    if args.runs is not None:
        overrides.append(f"runs={args.runs}")
    cfg = load_suite(args.suite, overrides)
    out = Path(args.out) if args.out else Path("runs") / "benchmark" / cfg.name
    if args.calibrate is not None:
        missing = [o for o, v in (("--field", args.field), ("--values", args.values),
                                  ("--calibrate-controller", args.calibrate_controller)) if v is None]
        if missing:
            raise ValueError(f"--calibrate needs {', '.join(missing)}")
        try:
            values = [float(v) for v in args.values.split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"--values: expected comma-separated numbers, got {args.values!r}") from None
        if not values:
            raise ValueError("--values: give at least one value")
        calibrate(cfg, args.calibrate, args.field, values, args.calibrate_controller, cfg.draws, out / "calibration")
        print(f"wrote {out / 'calibration' / 'calibration.json'}")
        return 0
    ps = parse_seed_list(args.param_seeds, "--param-seeds") if args.param_seeds else None
    ls = parse_seed_list(args.layout_seeds, "--layout-seeds") if args.layout_seeds else None
    args.on_interrupt = f"results so far are in {out / 'results'}; run the same command again to resume"
    if (args.headline is None) != (args.headline_json is None):
        raise ValueError("--headline and --headline-json go together (the README section and the JSON it names)")
    run_benchmark(cfg, out, tasks=args.tasks, controllers=args.controllers, param_seeds=ps, layout_seeds=ls, only_saved=args.only_saved)
    print(f"wrote {out / 'leaderboard.md'}, {out / 'leaderboard.json'} and {out / 'leaderboard.png'}")
    if args.headline is not None:
        import shutil
        import sys

        from ..benchmark import publish_headline

        argv = sys.argv[1:]
        keep, skip = [], False
        for a in argv:  # the command as run, less the publishing flags
            if skip:
                skip = False
                continue
            if a in ("--headline", "--headline-json"):
                skip = True
                continue
            if not a.startswith(("--headline=", "--headline-json=")):
                keep.append(a)
        Path(args.headline_json).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(out / "leaderboard.json", args.headline_json)
        publish_headline(args.headline, args.headline_json, " ".join(["swarm", *keep]))
        print(f"wrote the headline of {args.headline} from {args.headline_json}")
    return 0
