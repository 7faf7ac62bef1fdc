"""``swarm sweep --config configs/experiments/NAME.yaml [--backend local|ray] [--address ADDR] --out DIR``.

Runs every job of a parameter sweep (simulate, optimise + evaluate, train + evaluate) on a local
process pool or on Ray, appending one row per finished job to ``OUT/results.csv``; re-running
the same command on the same folder runs only the jobs not yet finished. Writes
``summary.csv``, ``summary.md`` and the heatmap ``summary.png``. See :mod:`train.sweep`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..limits import FIXED
from ._args import THREADS_HELP, add_no_progress, add_set, int_range, threads

NAME = "sweep"
HELP = "Parameter sweep (grid / list of points x seeds) on a local process pool or a Ray cluster."


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="sweep config: a name in configs/experiments/ or a YAML path")
    add_set(p, "config key, dotted for sections")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: a process pool on this machine (default); ray: Ray core tasks")
    p.add_argument("--address", help="Ray cluster address (e.g. auto or ray://HOST:10001); default: a local Ray")
    p.add_argument("--workers", type=threads,
                   help="processes (local) / CPUs of the local Ray, 1 to 4 x the cores (default: the config's "
                        "execution.workers, else os.cpu_count())")
    p.add_argument("--threads", type=threads, default=None,
                   help="torch threads of each job (default: the config's execution.threads_per_job, 1); "
                        + THREADS_HELP.removeprefix("torch threads, "))
    p.add_argument("--max-retries", type=int_range(0, FIXED["retries"], "retries"),
                   help="re-runs of a job whose worker died (default: the config's, 2)")
    p.add_argument("--summary-only", action="store_true", help="only rewrite the summary from results.csv")
    p.add_argument("--out", help="output folder (default runs/sweep/NAME); finished jobs in it are skipped")
    add_no_progress(p)


def run(args: argparse.Namespace) -> int:
    from ..sweep import load_sweep_config, run_sweep, write_summary

    if args.address and args.backend != "ray":
        raise ValueError("--address is for --backend ray")
    overrides = [*(args.overrides or []), *([f"execution.threads_per_job={args.threads}"] if args.threads else [])]
    cfg = load_sweep_config(args.config, overrides)
    out = Path(args.out) if args.out else Path("runs") / "sweep" / cfg.name
    if args.summary_only:
        write_summary(cfg, out)
    else:
        args.on_interrupt = (f"every finished job is in {out / 'results.csv'}; run the same command again to run "
                             "only the others")
        res = run_sweep(cfg, out, backend=args.backend, address=args.address, workers=args.workers,
                        max_retries=args.max_retries, progress=not args.no_progress)
        print(f"{res['total']} jobs: {res['skipped']} skipped (finished before), {res['ok']} ok, "
              f"{res['errors']} errors, {res['wall_s']:.1f} s on {res['backend']}")
    print(f"wrote {out / 'results.csv'}, {out / 'summary.md'} and {out / 'summary.png'}")
    return 0
