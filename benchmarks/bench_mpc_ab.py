"""MPC (receding-horizon re-planning, agents.mpc) on the native step against the torch step, in one process.

The same controller spec (default ``mpc``: every 5 s, one Adam iteration, a 20 s window, each
engagement from its best heuristic guess) is evaluated on the same P0 draws (paired:
:func:`train.evaluation.evaluate_controller`, one batch of ``--runs``) with the native step on and
off (:func:`swarm_env.sim.kernels.use_native_step`; off is the code path of main before issue 23's
port), interleaved ``--repeats`` times. Printed: the wall and CPU time of every run with the load, the
medians and their ratio, the re-plan compute, and the HVU survival (95 % Wilson interval) and
attackers destroyed of each arm (the two arms agree to float rounding: the same plans in float32
up to the last bits, so the same survival unless a draw sits on a rounding edge).

``--rev REV`` adds the arm ``REV``: the ``agents`` and ``train`` packages of that commit (exported
with ``git archive`` as ``agents_old`` / ``train_old``) on this checkout's simulator, native step
on; the simulator must be the same as the commit's (``git diff REV -- swarm_env`` empty), so the
arm measures the controller's and the evaluation's code alone, in the same process.

Run (issue 23)::

    python benchmarks/bench_mpc_ab.py --scenario small_20v5 --runs 200
    python benchmarks/bench_mpc_ab.py --scenario paper_100v25 --runs 200 --arms native
    python benchmarks/bench_mpc_ab.py --runs 200 --arms native --rev main --repeats 3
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

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agents import resolve_controller
from swarm_env import load_scenario
from swarm_env.sim.kernels import native_step
from train.evaluation import evaluate_controller

ROOT = Path(__file__).resolve().parent.parent


def export_old(rev: str, into: Path, packages: tuple[str, ...] = ("agents", "train")) -> None:
    """``packages`` of ``rev`` as ``<name>_old`` in ``into`` (their imports of each other renamed)."""
    if subprocess.run(["git", "-C", str(ROOT), "diff", "--quiet", rev, "--", "swarm_env"]).returncode != 0:
        raise SystemExit(f"--rev {rev}: its swarm_env differs from this checkout's; this A/B runs the old controller "
                         "on this simulator, so it needs the same one (use benchmarks/bench_opt_ab.py's export)")
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, *packages], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    for name in packages:
        (into / name).rename(into / f"{name}_old")
    pattern = re.compile(r"\b(from|import)\s+(" + "|".join(packages) + r")\b")
    for name in packages:
        for f in (into / f"{name}_old").rglob("*.py"):
            f.write_text(pattern.sub(r"\1 \2_old", f.read_text()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", default="mpc", help="controller spec (default: mpc with its defaults)")
    p.add_argument("--scenario", default="small_20v5")
    p.add_argument("--runs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--arms", default="native,torch", help="comma-separated: native, torch")
    p.add_argument("--rev", help="also the controller and evaluation of this commit (native step), e.g. main")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    sc = load_scenario(args.scenario)
    arms = args.arms.split(",")
    bad = [a for a in arms if a not in ("native", "torch")]
    if bad:
        raise SystemExit(f"--arms: unknown arm(s) {bad}: use native and/or torch (and --rev for an earlier commit)")
    code = {a: (resolve_controller, evaluate_controller) for a in arms}
    tmp = tempfile.TemporaryDirectory()
    if args.rev:
        export_old(args.rev, Path(tmp.name))
        sys.path.insert(0, tmp.name)
        code[args.rev] = (importlib.import_module("agents_old").resolve_controller,
                          importlib.import_module("train_old.evaluation").evaluate_controller)
        arms.append(args.rev)
    walls: dict[str, list[float]] = {a: [] for a in arms}
    cpus: dict[str, list[float]] = {a: [] for a in arms}
    res: dict[str, dict] = {}
    for r in range(args.repeats):
        for a in arms:
            native_step.use_native_step(a != "torch")
            resolve, evaluate = code[a]
            ctrl = resolve(args.controller, sc)
            t0, c0 = time.perf_counter(), time.process_time()
            out = evaluate(ctrl, sc, "P0", args.runs, args.seed, 0)
            w, cpu = time.perf_counter() - t0, time.process_time() - c0
            walls[a].append(w)
            cpus[a].append(cpu)
            cost = ctrl.cost_summary() if hasattr(ctrl, "cost_summary") else {}
            res[a] = dict(out, **cost)
            print(f"{a}, run {r}: {w:.1f} s wall, {cpu:.1f} s CPU (load {os.getloadavg()[0]:.2f}); re-plans {cost.get('replans')}, "
                  f"re-plan {cost.get('replan_wall_s', float('nan')):.1f} s "
                  f"({cost.get('replan_s_per_engagement', float('nan')):.4f} s / engagement)", flush=True)
    native_step.use_native_step(True)
    med = {a: statistics.median(v) for a, v in walls.items()}
    med_cpu = {a: statistics.median(v) for a, v in cpus.items()}
    print(f"{args.controller} on {args.scenario}, {args.runs} P0 runs, seed {args.seed}, {torch.get_num_threads()} thread(s)")
    print("| arm | wall median (s) | CPU median (s) | HVU survival (95 % CI) | attackers destroyed |")
    print("|---|---|---|---|---|")
    for a in arms:
        h, ad = res[a]["hvu_survival"], res[a]["attackers_destroyed"]
        print(f"| {a} | {med[a]:.1f} | {med_cpu[a]:.1f} | {h['mean']:.3f} ({h['lo']:.3f}-{h['hi']:.3f}) | {ad['mean']:.2f} |")
    for a in arms[1:]:
        print(f"speed-up {a} / {arms[0]}: {med[a] / med[arms[0]]:.2f}x wall, {med_cpu[a] / med_cpu[arms[0]]:.2f}x CPU "
              "(one thread: CPU is the wall of a quiet machine)")
    if args.rev and arms[0] in res:
        new, old = res[arms[0]]["per_run"]["hvu_alive"], res[args.rev]["per_run"]["hvu_alive"]
        print(f"paired HVU survival, {arms[0]} - {args.rev}: {float(new.mean() - old.mean()):+.3f} "
              f"({int((new != old).sum())} of {len(new)} runs differ)")
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
