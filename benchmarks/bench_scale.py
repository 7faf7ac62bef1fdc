"""Scaling: time per step and peak memory against N, all-pairs vs neighbour path, eager vs compiled, VMAS.

Run:  python benchmarks/bench_scale.py [--ns 100 1000 10000] [--batches 1 16] [--device cpu]
                                      [--vmas-python .venv-vmas/bin/python] [--out FILE] [--plot FILE]
      (or ``swarm bench scale``)

Constant density: N attackers (M = N / 4 defenders) in the ``paper_100v25`` layout scaled by
k = (N / 100)^(1/3) (cube side 10 k, distance 40 k, defender radius 8 k), so the number density is
that of 100 attackers in a cube of side 10 at every N. With ``--layout engaged`` (the default) the
defenders are placed uniformly inside the attackers' cube instead, so that every pair type
(cohesion, repulsion, both damage rates) is active in the timed steps; ``--layout standard``
keeps them on their sphere cap near the HVU (no attacker-defender pairs at the start). Steps are
timed shortly after the start (after a few warm-up steps), before cohesion contracts the swarm
(which raises the density, and the cost of the neighbour path, later in an engagement).

Each configuration runs in its own subprocess, so that its peak memory (resident set size above
the level before stepping; ``torch.cuda.max_memory_allocated`` on a GPU) is its own. The all-pairs
path at the largest sizes is timed over a single step. The cost exponent is the slope of log(time)
against log(N) between consecutive N (and a least-squares fit over all N). VMAS (a peer batched
simulator) runs in its own virtual environment (``--vmas-python``; it pulls legacy gym, so it is
never a project dependency) on its ``dispersion`` scenario with the same number of agents
(N + M) and batch, one food item, continuous random actions; speeds are compared as
agent-steps/s, measured in the same benchmark run.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

from train.commands._args import HelpFormatter  # every option's default in --help

ROOT = Path(__file__).resolve().parent.parent
VMAS_CODE = r"""
import json, resource, sys, time, torch, vmas
k, b, steps, threads = (int(v) for v in sys.argv[1:5])
if threads: torch.set_num_threads(threads)
t0 = time.perf_counter()
env = vmas.make_env("dispersion", num_envs=b, device="cpu", continuous_actions=True, seed=0, n_agents=k, n_food=1)
env.reset()
build = time.perf_counter() - t0
g = torch.Generator().manual_seed(0)
acts = [torch.rand(b, 2, generator=g) * 2 - 1 for _ in env.agents]
rss0 = int(open("/proc/self/statm").read().split()[1]) * 4096
with torch.no_grad():
    env.step(acts)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(acts)
    t = (time.perf_counter() - t0) / steps
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(json.dumps({"seconds_per_step": t, "peak_bytes": max(0, peak - rss0), "setup_seconds": build,
                  "vmas": vmas.__version__, "torch": torch.__version__}))
"""


# -- one configuration (child process) ----------------------------------------------------------
def _scenario(n: int, layout: str, interaction: str, compile_kernel: bool):
    from swarm_env import load_scenario

    k = (n / 100) ** (1 / 3)
    return load_scenario("paper_100v25", n_attackers=n, n_defenders=n // 4, attacker_spread=10 * k,
                         attacker_distance=40 * k, defender_radius=8 * k, interaction=interaction,
                         compile_kernel=compile_kernel)


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def run_one(n: int, b: int, path: str, compiled: bool, layout: str, device: str, threads: int, dtype: str) -> dict:
    import torch

    from swarm_env import Simulator

    if threads:
        torch.set_num_threads(threads)
    sc = _scenario(n, layout, path, compiled)
    sim = Simulator(sc, b, seed=0, device=device, dtype=getattr(torch, dtype))
    st = sim.reset()
    if layout == "engaged":
        g = torch.Generator().manual_seed(1)
        centre = st.attacker_pos.mean(1, keepdim=True).cpu()
        dfd = centre + (torch.rand(b, sc.n_defenders, 3, generator=g) - 0.5) * sc.attacker_spread
        sim.reset(defender_pos=dfd.to(device=device, dtype=sim.dtype))
    big = path == "all_pairs" and b * n * n > 2e8
    warm, steps = (1, 1) if big else (4, 20 if n * b <= 20000 else 8)
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    rss0 = _rss()
    t0 = time.perf_counter()
    with torch.no_grad():
        sim.rollout(n_steps=warm)
        if device == "cuda":
            torch.cuda.synchronize()
        first = time.perf_counter() - t0
        builds0 = sim._neighbors.builds if sim._neighbors else 0
        t0 = time.perf_counter()
        sim.rollout(n_steps=steps)
        if device == "cuda":
            torch.cuda.synchronize()
        t = (time.perf_counter() - t0) / steps
    if device == "cuda":
        peak = torch.cuda.max_memory_allocated()
    else:
        peak = max(0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - rss0)
    out = {"n_attackers": n, "n_defenders": n // 4, "agents": n + n // 4, "batch": b, "path": path,
           "compiled": compiled, "seconds_per_step": t, "timed_steps": steps, "warmup_seconds": first,
           "peak_bytes": peak, "agent_steps_per_s": b * (n + n // 4) / t, "device": device,
           "threads": torch.get_num_threads()}
    if sim._neighbors is not None:
        out["rebuilds_per_step"] = (sim._neighbors.builds - builds0) / steps
    if compiled:
        from swarm_env.sim.kernels import compiled as comp

        out["compile_seconds"] = comp.compile_seconds()
        out["compile_failed"] = comp._state["failed"]
    return out


# -- driver ---------------------------------------------------------------------------------------
def _child(args, n, b, path, compiled=False) -> dict | None:
    cmd = [sys.executable, __file__, "--child", json.dumps([n, b, path, compiled]), "--layout", args.layout,
           "--device", args.device, "--threads", str(args.threads), "--dtype", args.dtype]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout, cwd=ROOT,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    except subprocess.TimeoutExpired:
        return {"n_attackers": n, "batch": b, "path": path, "compiled": compiled, "error": f"timeout {args.timeout}s"}
    line = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
    if r.returncode != 0 or not line.startswith("{"):
        tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["?"]
        return {"n_attackers": n, "batch": b, "path": path, "compiled": compiled,
                "error": f"exit {r.returncode}: {tail[0][:200]}"}
    return json.loads(line)


def _vmas(args, agents: int, b: int) -> dict:
    py = Path(args.vmas_python)
    if not py.exists():
        return {"error": f"no VMAS environment at {py}; install it with: python3 -m venv .venv-vmas && "
                         ".venv-vmas/bin/pip install torch==2.13.0 vmas"}
    # VMAS steps cost ~0.5 ms per agent and more than linearly beyond a few thousand agents
    steps = 10 if agents * b <= 2000 else (3 if agents <= 5000 else 1)
    try:
        r = subprocess.run([str(py), "-c", VMAS_CODE, str(agents), str(b), str(steps), str(args.threads)],
                           capture_output=True, text=True, timeout=args.vmas_timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout {args.vmas_timeout}s"}
    line = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
    if r.returncode != 0 or not line.startswith("{"):
        return {"error": f"exit {r.returncode}: {((r.stderr or '?').strip().splitlines() or ['?'])[-1][:200]}"}
    out = json.loads(line)
    out["agent_steps_per_s"] = b * agents / out["seconds_per_step"]
    out["timed_steps"] = steps
    return out


def _slopes(ns, ts):
    pts = [(math.log(n), math.log(t)) for n, t in zip(ns, ts) if t]
    pair = [(b[1] - a[1]) / (b[0] - a[0]) for a, b in itertools.pairwise(pts)]
    if len(pts) >= 2:
        mx = sum(p[0] for p in pts) / len(pts)
        my = sum(p[1] for p in pts) / len(pts)
        fit = sum((p[0] - mx) * (p[1] - my) for p in pts) / sum((p[0] - mx) ** 2 for p in pts)
    else:
        fit = float("nan")
    return pair, fit


def _mb(v) -> str:
    return f"{v / 2**20:,.0f}" if isinstance(v, (int, float)) else "-"


def _plot(rows, vm, ns, batches, fits, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    styles = {"neighbor": "o-", "all_pairs": "s--"}
    colors = {1: "tab:blue", 16: "tab:red"}
    for b in batches:
        for p in ("all_pairs", "neighbor"):
            pts = [(r["n_attackers"], r["seconds_per_step"]) for r in rows
                   if r.get("path") == p and r.get("batch") == b and not r.get("compiled") and "error" not in r]
            if pts:
                x, y = zip(*pts)
                fit = fits.get((p, b))  # only with two or more N measured
                label = f"{p}, B={b}" + (f" (slope {fit['last']:.2f} from N={ns[-2]}, fit {fit['fit']:.2f})" if fit else "")
                ax.loglog(x, y, styles[p], color=colors.get(b), label=label)
        pts = [(n, v["seconds_per_step"]) for (n, bb), v in vm.items() if bb == b and "error" not in v]
        if pts:
            x, y = zip(*sorted(pts))
            ax.loglog(x, y, "^:", color=colors.get(b), alpha=0.6, label=f"VMAS dispersion, B={b}")
    n0 = ns[0]
    ref = [r for r in rows if r.get("path") == "neighbor" and r.get("batch") == batches[0] and r["n_attackers"] == n0
           and "error" not in r]
    if ref:
        t0 = ref[0]["seconds_per_step"]
        ax.loglog([n0, ns[-1]], [t0, t0 * ns[-1] / n0], color="grey", lw=0.8, alpha=0.6, label="slope 1")
        ax.loglog([n0, ns[-1]], [t0, t0 * (ns[-1] / n0) ** 2], color="grey", lw=0.8, ls="--", alpha=0.6, label="slope 2")
    ax.set_xlabel("attackers N (M = N / 4 defenders, constant density)")
    ax.set_ylabel("seconds per step (B engagements)")
    ax.set_title("Cost per step against N")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=HelpFormatter)
    ap.add_argument("--ns", type=int, nargs="+", default=[100, 1000, 10000])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--paths", nargs="+", default=["all_pairs", "neighbor"], choices=["all_pairs", "neighbor"])
    ap.add_argument("--compile-ns", type=int, nargs="*", default=[100, 1000],
                    help="N at which the all-pairs path is also timed compiled (torch.compile)")
    ap.add_argument("--layout", default="engaged", choices=["engaged", "standard"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--timeout", type=int, default=900, help="seconds per configuration")
    ap.add_argument("--vmas-python", default=str(ROOT / ".venv-vmas" / "bin" / "python"))
    ap.add_argument("--vmas-timeout", type=int, default=600, help="seconds per VMAS configuration")
    ap.add_argument("--no-vmas", action="store_true")
    ap.add_argument("--out", default="benchmarks/results/bench_scale.json")
    ap.add_argument("--plot", default="benchmarks/results/bench_scale.png")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        n, b, path, compiled = json.loads(args.child)
        print(json.dumps(run_one(n, b, path, compiled, args.layout, args.device, args.threads, args.dtype)))
        return {}

    import torch

    ns = sorted(args.ns)
    print(f"bench_scale: N = {ns}, M = N/4, B = {args.batches}, layout {args.layout}, {args.dtype}, {args.device}, "
          f"torch {torch.__version__}, threads {args.threads or torch.get_num_threads()}, "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs")
    rows, vm = [], {}
    for b in args.batches:
        for n in ns:
            for p in args.paths:
                rows.append(_child(args, n, b, p))
                print("  ", json.dumps(rows[-1]))
            if n in args.compile_ns and "all_pairs" in args.paths:
                rows.append(_child(args, n, b, "all_pairs", True))
                print("  ", json.dumps(rows[-1]))
            if not args.no_vmas:
                vm[(n, b)] = _vmas(args, n + n // 4, b)
                print("   VMAS", json.dumps(vm[(n, b)]))

    def get(n, b, p, c=False):
        for r in rows:
            if r.get("n_attackers") == n and r.get("batch") == b and r.get("path") == p and r.get("compiled", False) == c:
                return r if "error" not in r else None
        return None

    print()
    hdr = (f"{'N':>6} {'M':>5} {'B':>3} {'path':<10} {'s/step':>9} {'peak MB':>8} {'agent-steps/s':>14} "
           f"{'VMAS a-s/s':>11} {'x VMAS':>7} {'nbr x AP':>8}")
    print(hdr)
    print("-" * len(hdr))
    for b in args.batches:
        for n in ns:
            v = vm.get((n, b), {})
            for p, c in [(p, False) for p in args.paths] + ([("all_pairs", True)] if n in args.compile_ns else []):
                r = get(n, b, p, c)
                name = p + ("+jit" if c else "")
                if r is None:
                    print(f"{n:>6} {n // 4:>5} {b:>3} {name:<10} {'failed':>9}")
                    continue
                va = v.get("agent_steps_per_s")
                ratio = r["agent_steps_per_s"] / va if va else None
                ap_r = get(n, b, "all_pairs")
                sp = ap_r["seconds_per_step"] / r["seconds_per_step"] if (p == "neighbor" and ap_r) else None
                print(f"{n:>6} {n // 4:>5} {b:>3} {name:<10} {r['seconds_per_step']:>9.4f} {_mb(r['peak_bytes']):>8} "
                      f"{r['agent_steps_per_s']:>14,.0f} {(f'{va:,.0f}' if va else '-'):>11} "
                      f"{(f'{ratio:.1f}' if ratio else '-'):>7} {(f'{sp:.1f}' if sp else ''):>8}")
    fits = {}
    print("\ncost exponents (slope of log time against log N):")
    for b in args.batches:
        for p in args.paths:
            pts = [(n, get(n, b, p)["seconds_per_step"]) for n in ns if get(n, b, p)]
            if len(pts) < 2:
                continue
            pair, fit = _slopes(*zip(*pts))
            fits[(p, b)] = {"pairwise": pair, "fit": fit, "last": pair[-1]}
            segs = ", ".join(f"{a}->{c}: {s:.2f}" for (a, _), (c, _), s in zip(pts, pts[1:], pair))
            print(f"  {p:<10} B={b:<3} {segs}; least squares {fit:.2f}")
    print("\neager vs compiled all-pairs (torch.compile, inductor):")
    for b in args.batches:
        for n in args.compile_ns:
            e, c = get(n, b, "all_pairs"), get(n, b, "all_pairs", True)
            if e and c:
                print(f"  N={n:<6} B={b:<3} eager {e['seconds_per_step']:.5f} s, compiled {c['seconds_per_step']:.5f} s: "
                      f"x{e['seconds_per_step'] / c['seconds_per_step']:.2f}; compile {c.get('compile_seconds', 0):.1f} s"
                      + (f" (FAILED: {c['compile_failed']})" if c.get("compile_failed") else ""))
    result = {"ns": ns, "batches": args.batches, "layout": args.layout, "device": args.device, "dtype": args.dtype,
              "torch": torch.__version__, "threads": args.threads or torch.get_num_threads(), "rows": rows,
              "vmas": [{"agents": n + n // 4, "n_attackers": n, "batch": b, **v} for (n, b), v in vm.items()],
              "exponents": {f"{p}_B{b}": v for (p, b), v in fits.items()}}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    _plot(rows, vm, ns, args.batches, {k: v for k, v in fits.items()}, Path(args.plot))
    print(f"\nwrote {out} and {args.plot}")
    return result


if __name__ == "__main__":
    main()
