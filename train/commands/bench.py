"""``swarm bench NAME [ARGS...]``: run ``benchmarks/bench_NAME.py`` (e.g. ``swarm bench sim``)."""

from __future__ import annotations

import argparse
import runpy
import sys
from pathlib import Path

NAME = "bench"
HELP = ("Run a benchmark from benchmarks/ (sim, env, opt, ...); extra arguments go to the script "
        "(swarm bench NAME --help: its options and their defaults).")

BENCH_DIR = Path(__file__).resolve().parents[2] / "benchmarks"


def available() -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in BENCH_DIR.glob("bench_*.py"))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("name", nargs="?", help=f"benchmark name: one of {', '.join(available()) or '(none found)'}")
    p.add_argument("args", nargs=argparse.REMAINDER, help="arguments passed to the benchmark script")


def run(args: argparse.Namespace) -> int:
    if args.name is None:
        raise ValueError(f"name a benchmark: swarm bench NAME [ARGS...], NAME one of {', '.join(available())} "
                         "(swarm bench NAME --help: its options; the peers' venvs: make bench-venvs)")
    script = BENCH_DIR / f"bench_{args.name}.py"
    if not script.exists():
        raise ValueError(f"unknown benchmark {args.name!r}: choose one of {available()}")
    old = sys.argv
    sys.argv = [str(script), *args.args]
    try:
        runpy.run_path(str(script), run_name="__main__")
    finally:
        sys.argv = old
    return 0
