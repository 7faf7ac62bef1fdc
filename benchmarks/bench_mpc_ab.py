"""MPC (receding-horizon re-planning, agents.mpc) on the native step against the torch step, in one process.

The same controller spec (default ``mpc``: every 5 s, one Adam iteration, a 20 s window, each
engagement from its best heuristic guess) is evaluated on the same P0 draws (paired:
:func:`train.evaluation.evaluate_controller`, one batch of ``--runs``) with the native step on and
off (:func:`swarm_env.sim.kernels.use_native_step`; off is the code path of main before issue 23's
port), interleaved ``--repeats`` times. Printed: the wall and CPU time of every run with the load, the
medians and their ratio, the re-plan compute, and the HVU survival (95 % Wilson interval) and
attackers destroyed of each arm (the two arms agree to float rounding: the same plans in float32
up to the last bits, so the same survival unless a draw sits on a rounding edge).

Run (issue 23)::

    python benchmarks/bench_mpc_ab.py --scenario small_20v5 --runs 200
    python benchmarks/bench_mpc_ab.py --scenario paper_100v25 --runs 200 --arms native
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents import resolve_controller
from swarm_env import load_scenario
from swarm_env.sim.kernels import native_step
from train.evaluation import evaluate_controller


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", default="mpc", help="controller spec (default: mpc with its defaults)")
    p.add_argument("--scenario", default="small_20v5")
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--arms", default="native,torch", help="comma-separated: native, torch")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    sc = load_scenario(args.scenario)
    arms = args.arms.split(",")
    walls: dict[str, list[float]] = {a: [] for a in arms}
    res: dict[str, dict] = {}
    for r in range(args.repeats):
        for a in arms:
            native_step.use_native_step(a == "native")
            ctrl = resolve_controller(args.controller, sc)
            t0, c0 = time.perf_counter(), time.process_time()
            out = evaluate_controller(ctrl, sc, "P0", args.runs, args.seed, 0)
            w, cpu = time.perf_counter() - t0, time.process_time() - c0
            walls[a].append(w)
            cost = ctrl.cost_summary() if hasattr(ctrl, "cost_summary") else {}
            res[a] = dict(out, **cost)
            print(f"{a} step, run {r}: {w:.1f} s wall, {cpu:.1f} s CPU (load {os.getloadavg()[0]:.2f}); re-plans {cost.get('replans')}, "
                  f"re-plan {cost.get('replan_wall_s', float('nan')):.1f} s "
                  f"({cost.get('replan_s_per_engagement', float('nan')):.4f} s / engagement)", flush=True)
    native_step.use_native_step(True)
    med = {a: statistics.median(v) for a, v in walls.items()}
    print(f"{args.controller} on {args.scenario}, {args.runs} P0 runs, seed {args.seed}, {torch.get_num_threads()} thread(s)")
    print("| arm | wall median (s) | HVU survival (95 % CI) | attackers destroyed |")
    print("|---|---|---|---|")
    for a in arms:
        h, ad = res[a]["hvu_survival"], res[a]["attackers_destroyed"]
        print(f"| {a} step | {med[a]:.1f} | {h['mean']:.3f} ({h['lo']:.3f}-{h['hi']:.3f}) | {ad['mean']:.2f} |")
    if len(arms) == 2:
        print(f"speed-up {arms[1]} / {arms[0]}: {med[arms[1]] / med[arms[0]]:.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
