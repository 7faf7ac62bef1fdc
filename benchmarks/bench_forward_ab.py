"""Forward simulator speed of this checkout against an earlier commit, in one process.

The ``swarm_env`` package of ``--rev`` is exported with ``git archive`` into a temporary folder,
renamed ``swarm_env_old`` and imported next to today's; both roll the same scenario out (P2,
stationary defenders, ``--steps`` steps) in interleaved repeats and the medians are compared.
Today's log-space hazard rollout (``log_hazard=True``, the optimisers' objective) is timed too.

Run (issue 12's measurement)::

    python benchmarks/bench_forward_ab.py --rev 6a3eb34 --scenarios small_20v5 paper_50v50 --batch 64
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def export_old(rev: str, into: Path) -> None:
    """``swarm_env`` of ``rev`` as the package ``swarm_env_old`` in ``into``."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "swarm_env"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    (into / "swarm_env").rename(into / "swarm_env_old")
    for f in (into / "swarm_env_old").rglob("*.py"):
        f.write_text(re.sub(r"\bswarm_env\b", "swarm_env_old", f.read_text()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rev", required=True, help="the earlier commit")
    p.add_argument("--scenarios", nargs="+", default=["small_20v5", "paper_50v50"])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    # the old package looks its scenarios up in configs/ (it predates the packaged copies)
    os.environ.setdefault("SWARM_SCENARIO_DIR", str(ROOT / "configs" / "scenarios"))
    with tempfile.TemporaryDirectory() as tmp:
        export_old(args.rev, Path(tmp))
        sys.path.insert(0, tmp)
        old = importlib.import_module("swarm_env_old")
        new = importlib.import_module("swarm_env")
        print("| scenario | B | old (s) | new (s) | new + log_hazard (s) | new/old speed | log_hazard cost |")
        print("|---|---|---|---|---|---|---|")
        for name in args.scenarios:
            sims = {k: m.Simulator(m.load_scenario(name, mode="P2"), args.batch, seed=0) for k, m in (("old", old), ("new", new))}
            times: dict[str, list[float]] = {"old": [], "new": [], "log": []}
            for _ in range(args.repeats):
                for k in ("old", "new", "log"):
                    sim = sims["old" if k == "old" else "new"]
                    sim.reset(seed=0)
                    t0 = time.perf_counter()
                    with torch.no_grad():
                        sim.rollout(n_steps=args.steps, **({"log_hazard": True} if k == "log" else {}))
                    times[k].append(time.perf_counter() - t0)
            m = {k: statistics.median(v) for k, v in times.items()}
            print(f"| {name} | {args.batch} | {m['old']:.2f} | {m['new']:.2f} | {m['log']:.2f} | "
                  f"{m['old'] / m['new']:.2f}x | {m['log'] / m['new']:.2f}x |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
