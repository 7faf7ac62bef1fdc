"""A ``swarm`` command of this checkout against earlier commits: wall time and results, interleaved.

Every ``--rev`` (default: 83e04a0, the issue's baseline, and ``main``, the code before issue 23's
port) is exported with ``git archive`` into a temporary folder and run with this venv's Python
(``PYTHONPATH`` puts its packages first, one thread); the arms run ``--repeats`` times in turn.
Printed: each run's wall time, its CPU time (the command's user + system seconds: on a loaded
machine the closer measure of its cost) and the load, the medians, and for ``optimize`` the objective of every
iteration of each arm against the first (the largest difference, relative to the objective's scale)
and the final 1 - Q0.

Run (issue 23)::

    python benchmarks/bench_cli_ab.py -- optimize --scenario small_20v5 --mode P2 --iters 60
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def export(rev: str, into: Path) -> Path:
    into.mkdir(parents=True)
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    return into


def run(cmd: list[str], root: Path, out: Path | None, env_extra: dict) -> tuple[float, str]:
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1", **env_extra}
    full = [*cmd, "--out", str(out)] if out is not None else cmd
    if full[0] == "python":
        full = [sys.executable, *full[1:]]
    else:
        full = [sys.executable, "-m", "train.cli", *full]
    t0, c0 = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    done = subprocess.run(full, cwd=root, env=env, capture_output=True, text=True)
    wall, c1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode:
        raise SystemExit(f"{' '.join(full)} (in {root}) failed:\n{done.stderr[-3000:]}")
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    return wall, cpu, done.stdout


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rev", action="append", help="an earlier commit (repeatable; default 83e04a0 and main)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--no-out", action="store_true", help="the command takes no --out (a script)")
    p.add_argument("cmd", nargs=argparse.REMAINDER, help="after --: the swarm subcommand and its arguments")
    args = p.parse_args(argv)
    cmd = args.cmd[1:] if args.cmd and args.cmd[0] == "--" else args.cmd
    revs = args.rev or ["83e04a0", "main"]
    with tempfile.TemporaryDirectory() as tmp:
        arms = {rev: export(rev, Path(tmp) / f"rev-{i}") for i, rev in enumerate(revs)}
        arms["this checkout"] = ROOT
        walls: dict[str, list[float]] = {a: [] for a in arms}
        cpus: dict[str, list[float]] = {a: [] for a in arms}
        outs: dict[str, Path] = {}
        stdout: dict[str, str] = {}
        for r in range(args.repeats):
            for i, (arm, root) in enumerate(arms.items()):
                out = None if args.no_out else Path(tmp) / f"out-{i}-{r}"
                w, cpu, so = run(cmd, root, out, {})
                walls[arm].append(w)
                cpus[arm].append(cpu)
                stdout[arm] = so
                if out is not None:
                    outs[arm] = out
                print(f"{arm} run {r}: {w:.1f} s wall, {cpu:.1f} s CPU (load {os.getloadavg()[0]:.2f})", flush=True)
        m = {a: statistics.median(v) for a, v in walls.items()}
        print("median wall: " + ", ".join(f"{a} {m[a]:.1f} s" for a in arms)
              + f"; {revs[0]} / this checkout {m[revs[0]] / m['this checkout']:.1f}x")
        first = revs[0]
        if outs and (outs[first] / "results.json").exists():
            res = {a: json.loads((o / "results.json").read_text()) for a, o in outs.items()}
            h = {a: [row["objective"] for row in r["history"]] for a, r in res.items()}
            scale = max(abs(v) for v in h[first])
            for a in arms:
                diff = max(abs(x - y) for x, y in zip(h[first], h[a]))
                print(f"{a}: {len(h[a])} rows, largest difference to {first}'s {diff:.3g} (relative {diff / scale:.2e}); "
                      f"final objective {res[a]['objective']:.8g}, 1 - Q0 {res[a].get('one_minus_q0', float('nan')):.6g}")
            for i in (0, 1, 5, 10, 20, 40, len(h[first]) - 1):
                if i < len(h[first]):
                    print(f"  row {i}: " + "  ".join(f"{a} {h[a][i]:.8g}" for a in arms if i < len(h[a])))
        else:
            for a in arms:
                print(f"--- {a} output (tail)\n{stdout[a][-1500:]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
