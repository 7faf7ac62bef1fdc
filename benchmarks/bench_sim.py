"""Simulator throughput: engagement-steps/s and agent-steps/s, forward and forward + backward.

Run:  python benchmarks/bench_sim.py [--scenario paper_100v25] [--batches 1 64 1024] [--out FILE]
      (or ``swarm bench sim``)

For each mode and batch size B it times a forward rollout under ``torch.no_grad`` (best of
``--repeats``), and for P2 the forward + backward pass of the gradient of -log Q_0 with respect
to a prescribed defender trajectory. In the same process it times the vectorised NumPy peer
(:mod:`benchmarks.numpy_peer`: one engagement, (N, N) and (N, M) arrays, no Python loop over agents,
the simulator's dtype; checked against :mod:`swarm_env.sim.reference` first) so that speed is also
reported as a ratio ("x NumPy"), which is robust to the machine's noise; the loop-style oracle
:mod:`swarm_env.sim.reference` is timed too, for reference.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from numpy_peer import NumpyPeer, check_against_reference

from swarm_env import MODES, Simulator, load_scenario
from swarm_env.sim.reference import RefState, reference_step
from train.commands._args import HelpFormatter  # every option's default in --help


def _best(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def _steps_for(b: int) -> int:
    return max(5, min(200, 12800 // b))


def bench_forward(sc, mode: str, b: int, repeats: int, dtype, into: int = 400) -> float:
    sim = Simulator(sc, b, seed=0, mode=mode, dtype=dtype)
    sim.reset()
    with torch.no_grad():
        sim.rollout(n_steps=into)  # the window's start (see --into)
    steps = _steps_for(b)
    start = sim.state

    def run():
        sim.set_state(start)  # re-run the same window
        with torch.no_grad():
            sim.rollout(n_steps=steps)

    return _best(run, repeats) / steps


def bench_backward(sc, b: int, repeats: int, dtype, steps: int, into: int = 400) -> tuple[float, float]:
    """(seconds per step forward with graph, seconds per step forward + backward) in P2."""
    sim = Simulator(sc, b, seed=0, mode="P2", dtype=dtype)
    sim.reset()
    with torch.no_grad():
        sim.rollout(n_steps=into)
    start = sim.state
    traj0 = start.defender_pos[None].expand(steps + 1, -1, -1, -1).clone()

    def fwd(backward: bool):
        sim.set_state(start)
        traj = traj0.clone().requires_grad_(True)
        h = sim.rollout(defender_pos=traj, n_steps=steps)
        loss = -h.hvu_log_q[-1].sum() + h.attacker_q[-1].sum()
        if backward:
            loss.backward()

    return _best(lambda: fwd(False), repeats) / steps, _best(lambda: fwd(True), repeats) / steps


def _engagement_state(sc):
    """The P2 state of engagement 0, 400 steps into the engagement, as float64 NumPy arrays."""
    sim = Simulator(sc, 1, seed=0, dtype=torch.float64, mode="P2")
    sim.reset()
    sim.rollout(n_steps=400)
    s = sim.state
    g = lambda t: t[0].numpy().astype(float)  # noqa: E731
    return (g(s.attacker_pos), g(s.attacker_vel), g(s.attacker_q), g(s.attacker_alive).astype(bool),
            g(s.defender_pos), g(s.defender_vel), g(s.defender_q), g(s.defender_alive).astype(bool),
            g(s.hvu_pos), float(s.hvu_q[0]), True)


def bench_numpy(sc, repeats: int, dtype=np.float32) -> float:
    """Seconds per step of one engagement in the vectorised NumPy peer (P2, the same window)."""
    sc2 = sc.replace(mode="P2")
    peer = NumpyPeer(sc2, dtype)
    st = peer.state(*_engagement_state(sc))
    u = np.zeros((sc.n_defenders, 3))
    steps = 30

    def run():
        x = st
        for _ in range(steps):
            x = peer.step(x, u)

    return _best(run, repeats) / steps


def bench_reference(sc, repeats: int) -> float:
    """Seconds per step of one engagement in the loop-style oracle :mod:`swarm_env.sim.reference`."""
    sc2 = sc.replace(mode="P2")
    u = np.zeros((sc.n_defenders, 3))
    st = reference_step(sc2, RefState(*_engagement_state(sc)), u)  # caches F
    steps = 30

    def run():
        x = st
        for _ in range(steps):
            x = reference_step(sc2, x, u)

    return _best(run, repeats) / steps


def bench_batch(sc, b: int, args, dtype, np_step: float, agents: int, into: int) -> list[dict]:
    """The rows of one batch size in one window: each mode's forward, P2's forward + backward."""
    rows = []

    def row(mode: str, kind: str, t: float, **extra) -> dict:
        r = {"mode": mode, "batch": b, "into": into, "pass": kind, "seconds_per_step": t,
             "engagement_steps_per_s": b / t, "agent_steps_per_s": b * agents / t,
             "speedup_vs_numpy": b * np_step / t, **extra}
        rows.append(r)
        print(f"{mode:<5} {b:>5} {kind:<8} {r['engagement_steps_per_s']:>19,.0f} {r['agent_steps_per_s']:>15,.0f} "
              f"{r['speedup_vs_numpy']:>9.1f}", end="")
        return r

    for mode in args.modes:
        row(mode, "forward", bench_forward(sc, mode, b, args.repeats, dtype, into))
        print()
    if args.compiled:  # the same kernel through torch.compile (scenario field compile_kernel)
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            t = bench_forward(sc.replace(compile_kernel=True), "P2", b, args.repeats, dtype, into)
        row("P2", "fwd-jit", t)
        print("   (torch.compile of the all-pairs kernel)")
    steps = args.backward_steps if b < 1024 else max(5, args.backward_steps // 2)
    f, fb = bench_backward(sc, b, max(1, args.repeats - 1), dtype, steps, into)
    row("P2", "fwd+bwd", fb, backward_over_forward_with_graph=fb / f)
    print(f"   (fwd+bwd / fwd = {fb / f:.2f})")
    return rows


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=HelpFormatter)
    ap.add_argument("--scenario", default="paper_100v25")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES), help="forward modes to time")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--backward-steps", type=int, default=20)
    ap.add_argument("--into", type=int, nargs="+", default=[400, 650],
                    help="window starts (steps into the engagement). paper_100v25: at 400 (t = 20 s) the swarm "
                         "is still ~12 from the defenders (no pair within either damage kernel's range); at 650 "
                         "it is among them (a third of the attacker-defender pairs within range)")
    ap.add_argument("--compiled", action="store_true", help="also time the torch.compile'd all-pairs kernel (P2)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as every swarm command)")
    ap.add_argument("--out", default="benchmarks/results/bench_sim.json")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    sc = load_scenario(args.scenario)
    dtype = getattr(torch, args.dtype)
    agents = sc.n_attackers + sc.n_defenders
    from swarm_env.sim import kernels

    kernel = "native (swarm_env.sim.kernels.native)" if kernels.native_kernel_active(torch.empty(0, dtype=dtype)) else "torch"
    print(f"{sc.name}: N={sc.n_attackers}, M={sc.n_defenders}, {args.dtype}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, {platform.processor() or platform.machine()}, pair kernel: {kernel}")
    worst = check_against_reference(sc.replace(mode="P2"), steps=10, into=400)
    if worst > 1e-9:
        raise SystemExit(f"the NumPy peer disagrees with swarm_env.sim.reference (relative {worst:.1e})")
    np_step = bench_numpy(sc, args.repeats, np.dtype(args.dtype))
    ref_step = bench_reference(sc, args.repeats)
    print(f"NumPy peer (vectorised, {args.dtype}; agrees with swarm_env.sim.reference to {worst:.0e}): "
          f"{1 / np_step:,.0f} engagement-steps/s ({agents / np_step:,.0f} agent-steps/s); "
          f"loop-style reference: {1 / ref_step:,.0f} engagement-steps/s\n")
    rows = []
    hdr = f"{'mode':<5} {'B':>5} {'pass':<8} {'engagement-steps/s':>19} {'agent-steps/s':>15} {'x NumPy':>9}"
    print(hdr)
    print("-" * len(hdr))
    for into in args.into:
        print(f"window: steps {into}-")
        for b in args.batches:
            rows += bench_batch(sc, b, args, dtype, np_step, agents, into)
    result = {"scenario": sc.name, "dtype": args.dtype, "pair_kernel": kernel, "torch": torch.__version__, "threads": torch.get_num_threads(),
              "numpy_engagement_steps_per_s": 1 / np_step,
              "numpy_peer": "benchmarks/numpy_peer.py", "reference_engagement_steps_per_s": 1 / ref_step, "rows": rows}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
