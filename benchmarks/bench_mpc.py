"""Receding-horizon re-planning (agents.mpc) against its open-loop plan, under one P0 Monte Carlo.

For one scenario and one plan (a ``swarm optimize`` run folder or trajectory file), evaluates on
the same P0 draws (paired): the open-loop plan, the plan tracked with feedback (``plan:``), and
MPC for every combination of ``--replan-every`` and ``--iters``; prints a markdown table of HVU
survival (95 % Wilson interval), attackers destroyed, the evaluation's wall time and the re-plan
compute per engagement, and writes it as JSON with ``--out``.

Run::

    python benchmarks/bench_mpc.py --plan runs/opt_small --scenario small_20v5 --runs 200 \\
        --replan-every 5 2.5 --iters 2 4 [--threads 1] [--out benchmarks/results/mpc_small.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents import resolve_controller
from swarm_env import load_scenario
from train.commands._args import RawHelpFormatter  # every option's default in --help
from train.evaluation import evaluate_controller, summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=RawHelpFormatter)
    p.add_argument("--plan", required=True, help="swarm optimize run folder or trajectory .npz")
    p.add_argument("--scenario", default="small_20v5")
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layout-seed", type=int, default=0)
    p.add_argument("--replan-every", type=float, nargs="+", default=[5.0])
    p.add_argument("--iters", type=int, nargs="+", default=[3])
    p.add_argument("--window", type=float, nargs="+", default=[20.0],
                   help="prediction windows in seconds (0: to t_final)")
    p.add_argument("--lr", type=float, default=0.3)
    p.add_argument("--no-baselines", action="store_true", help="skip the open-loop and tracking rows")
    p.add_argument("--mode", default="P2", choices=["P1", "P2", "P3"], help="the model re-planned in")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", help="write the rows as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    sc = load_scenario(args.scenario)
    specs = [] if args.no_baselines else [("open loop", args.plan), ("plan tracking", f"plan:{args.plan}")]
    for w in args.window:
        win = "null" if w <= 0 else w
        wl = "to t_f" if w <= 0 else f"{w:g} s"
        specs += [(f"MPC every {r:g} s, {i} iters, window {wl}",
                   f"mpc:{args.plan}?replan_every={r}&iters={i}&lr={args.lr}&mode={args.mode}&window={win}")
                  for r in args.replan_every for i in args.iters]
    rows = []
    print("| controller | HVU survival (95 % CI) | attackers destroyed | wall (s) | re-plans | re-plan s / engagement |")
    print("|---|---|---|---|---|---|")
    for label, spec in specs:
        ctrl = resolve_controller(spec, sc)
        t0 = time.perf_counter()
        res = summary(evaluate_controller(ctrl, sc, "P0", args.runs, args.seed, args.layout_seed), curves=False)
        wall = time.perf_counter() - t0
        cost = res.get("controller_cost", {})
        row = dict(label=label, spec=spec, **{**res, "wall_s": wall})
        rows.append(row)
        h, a = res["hvu_survival"], res["attackers_destroyed"]
        print(f"| {label} | {h['mean']:.3f} [{h['lo']:.3f}, {h['hi']:.3f}] | {a['mean']:.2f} | {wall:.0f} | "
              f"{cost.get('replans', '-')} | {cost.get('replan_s_per_engagement', 0.0):.3f} |", flush=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(dict(args=vars(args), rows=rows), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
