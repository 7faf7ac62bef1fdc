"""Benchmark of the trajectory optimiser's building blocks (issue 4, "Performance").

Measures, for one scenario (default paper_100v25, P2, order 15, B = 1):

* one forward rollout (no gradient) through the trajectory controller;
* one objective gradient (forward with autograd + backward); target <= 5 x forward;
* a finite-difference gradient, what a derivative-free solver pays: D + 1 rollouts for the D free
  control points, timed as batched rollouts (``--fd-chunk`` perturbations per batch) and
  extrapolated to D, and as D + 1 serial rollouts (forward x (D + 1));
* the P0 evaluation of ``--runs`` realisations in one batch (target < 30 s for 200 runs).

Each time is the minimum of ``--repeat`` runs (the machine is shared; the minimum is the least
disturbed). Run: ``python benchmarks/bench_opt.py [--scenario paper_100v25] [--threads 2]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents.base import StationaryController
from agents.optimizer import TrajectoryObjective, heuristic_guesses
from agents.trajectory import TrajectoryController
from swarm_env import Simulator
from train.commands._args import RawHelpFormatter  # every option's default in --help
from train.evaluation import evaluate_controller


def best_of(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=RawHelpFormatter)
    ap.add_argument("--scenario", default="paper_100v25")
    ap.add_argument("--mode", default="P2")
    ap.add_argument("--order", type=int, default=15)
    ap.add_argument("--dtype", default="float32")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--fd-chunk", type=int, default=64)
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write the numbers to this file")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    obj = TrajectoryObjective(args.scenario, args.mode, 0, args.order, args.dtype)
    guesses = dict(heuristic_guesses(obj.scenario, obj.defender_pos.numpy(), args.order))
    x = obj.projection(guesses[f"shell r=2 arrive={max(3, args.order // 2)}"][:, 2:])
    obj.value(x)  # warm up
    t_fwd = best_of(lambda: obj.value(x), args.repeat)
    t_grad = best_of(lambda: obj.value_and_grad(x), args.repeat)
    d = int(np.prod(obj.free_shape))

    # batched finite differences: one engagement per perturbed trajectory
    chunk = min(args.fd_chunk, d)
    sim = Simulator(obj.scenario, batch_size=chunk, seed=0, dtype=obj.dtype)
    eps = 1e-3
    xs = np.repeat(x[None], chunk, 0)
    flat = xs.reshape(chunk, -1)
    flat[np.arange(chunk), np.arange(chunk)] += eps
    grids = torch.stack([obj.grid(torch.as_tensor(xi, dtype=obj.dtype)) for xi in xs], 1)  # (T+1, B, M, 3)

    def fd_chunk() -> None:
        with torch.no_grad():
            sim.reset(attacker_pos=obj.attacker_pos, defender_pos=obj.defender_pos)
            sim.rollout(TrajectoryController(grids, check_start=False))

    t_chunk = best_of(fd_chunk, max(1, args.repeat - 1))
    t_fd_batched = t_chunk * d / chunk + t_fwd
    t_fd_serial = t_fwd * (d + 1)

    sc = obj.scenario
    traj = obj.trajectory(x)
    t_p0 = best_of(lambda: evaluate_controller(TrajectoryController(traj), sc, "P0", args.runs, 0, 0), max(1, args.repeat - 1))
    t_p0_stat = best_of(lambda: evaluate_controller(StationaryController(), sc, "P0", args.runs, 0, 0), 1)

    res = dict(scenario=sc.name, mode=args.mode, order=args.order, dtype=args.dtype, threads=torch.get_num_threads(),
               free_parameters=d, forward_s=t_fwd, gradient_s=t_grad, gradient_over_forward=t_grad / t_fwd,
               fd_batched_chunk=chunk, fd_batched_s=t_fd_batched, fd_serial_s=t_fd_serial,
               fd_batched_over_gradient=t_fd_batched / t_grad, fd_serial_over_gradient=t_fd_serial / t_grad,
               p0_runs=args.runs, p0_trajectory_s=t_p0, p0_stationary_s=t_p0_stat)
    print(f"{sc.name} {args.mode} order {args.order} ({args.dtype}, {res['threads']} threads), D = {d} free parameters")
    print(f"  forward rollout          {t_fwd:8.3f} s")
    print(f"  autograd gradient        {t_grad:8.3f} s   = {t_grad / t_fwd:5.2f} x forward (target <= 5)")
    print(f"  FD gradient, batched     {t_fd_batched:8.3f} s   = {t_fd_batched / t_grad:5.1f} x autograd "
          f"(chunks of {chunk}, extrapolated to D)")
    print(f"  FD gradient, serial      {t_fd_serial:8.3f} s   = {t_fd_serial / t_grad:5.1f} x autograd (D + 1 forwards)")
    print(f"  P0 evaluation, {args.runs} runs  {t_p0:8.3f} s (trajectory), {t_p0_stat:.3f} s (stationary); target < 30 s")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
