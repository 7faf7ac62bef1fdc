"""Forward simulator speed of this checkout against an earlier commit, in one process.

The ``swarm_env`` package of ``--rev`` is exported with ``git archive`` into a temporary folder,
renamed ``swarm_env_old`` and imported next to today's; both roll the same scenario out (P2,
stationary defenders, ``--steps`` steps) in interleaved repeats and the medians are compared.
Today's log-space hazard rollout (``log_hazard=True``, the optimisers' objective) is timed too.
With ``--backward`` both also time the gradient of bench_sim's P2 objective (-log Q_0 + sum of the
attackers' q) with respect to a prescribed defender trajectory: forward with graph, and forward +
backward, so fwd+bwd / fwd comes from the same interleaved runs.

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

from train.commands._args import RawHelpFormatter  # every option's default in --help

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def export_old(rev: str, into: Path) -> None:
    """``swarm_env`` of ``rev`` as the package ``swarm_env_old`` in ``into``."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "swarm_env"], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    (into / "swarm_env").rename(into / "swarm_env_old")
    for f in (into / "swarm_env_old").rglob("*.py"):
        f.write_text(re.sub(r"\bswarm_env\b", "swarm_env_old", f.read_text()))


def _grad_time(sim, start, steps: int, backward: bool) -> float:
    """Seconds of one P2 rollout with a graph over a prescribed defender trajectory (and its backward)."""
    sim.set_state(start)
    traj = start.defender_pos[None].expand(steps + 1, -1, -1, -1).clone().requires_grad_(True)
    t0 = time.perf_counter()
    h = sim.rollout(defender_pos=traj, n_steps=steps)
    loss = -h.hvu_log_q[-1].sum() + h.attacker_q[-1].sum()
    if backward:
        loss.backward()
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=RawHelpFormatter)
    p.add_argument("--rev", required=True, help="the earlier commit")
    p.add_argument("--scenarios", nargs="+", default=["small_20v5", "paper_50v50"])
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--backward", action="store_true", help="also time forward with graph and forward + backward")
    p.add_argument("--into", type=int, default=0, help="steps rolled out before the timed window (400: the engagement)")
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
        grad_rows = []
        for name in args.scenarios:
            sims = {k: m.Simulator(m.load_scenario(name, mode="P2"), args.batch, seed=0) for k, m in (("old", old), ("new", new))}
            starts = {}
            for k, sim in sims.items():
                sim.reset(seed=0)
                if args.into:
                    with torch.no_grad():
                        sim.rollout(n_steps=args.into)
                starts[k] = sim.state
            times: dict[str, list[float]] = {"old": [], "new": [], "log": []}
            gtimes: dict[str, list[float]] = {f"{k}_{w}": [] for k in ("old", "new") for w in ("f", "fb")}
            for _ in range(args.repeats):
                for k in ("old", "new", "log"):
                    sim = sims["old" if k == "old" else "new"]
                    sim.set_state(starts["old" if k == "old" else "new"])
                    t0 = time.perf_counter()
                    with torch.no_grad():
                        sim.rollout(n_steps=args.steps, **({"log_hazard": True} if k == "log" else {}))
                    times[k].append(time.perf_counter() - t0)
                if args.backward:
                    for k in ("old", "new"):
                        for w in ("f", "fb"):
                            gtimes[f"{k}_{w}"].append(_grad_time(sims[k], starts[k], args.steps, w == "fb"))
            m = {k: statistics.median(v) for k, v in times.items()}
            print(f"| {name} | {args.batch} | {m['old']:.2f} | {m['new']:.2f} | {m['log']:.2f} | "
                  f"{m['old'] / m['new']:.2f}x | {m['log'] / m['new']:.2f}x |", flush=True)
            if args.backward:
                g = {k: statistics.median(v) for k, v in gtimes.items()}
                grad_rows.append(f"| {name} | {args.batch} | {g['old_f']:.2f} | {g['old_fb']:.2f} | {g['new_f']:.2f} | "
                                 f"{g['new_fb']:.2f} | {g['old_fb'] / g['new_fb']:.2f}x | "
                                 f"{g['old_fb'] / g['old_f']:.2f}, {g['new_fb'] / g['new_f']:.2f} |")
        if grad_rows:
            print("\n| scenario | B | old fwd (graph) (s) | old fwd+bwd (s) | new fwd (graph) (s) | new fwd+bwd (s) | "
                  "fwd+bwd new/old speed | fwd+bwd / fwd (old, new) |")
            print("|---|---|---|---|---|---|---|---|")
            print("\n".join(grad_rows), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
