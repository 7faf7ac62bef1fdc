"""The optimiser's objective (forward and gradient): this checkout against an earlier commit, in one process.

``swarm_env`` and ``agents`` of ``--rev`` (default 83e04a0, the issue's baseline) are exported with
``git archive`` into a temporary folder as ``swarm_env_old`` and ``agents_old`` and imported next to
today's. Arms, timed in interleaved repeats: ``old`` (the earlier commit), ``torch step`` (this
checkout with the native step off, :func:`swarm_env.sim.kernels.use_native_step`: the code path of
main before issue 23's port) and ``native step``. Each builds the same
:class:`agents.optimizer.TrajectoryObjective` (bench_opt.py's: scenario, mode, order 15, B = 1, the
heuristic shell guess) and times one forward rollout (``value``) and one objective gradient
(``value_and_grad``). Printed: the median and the minimum of every arm, gradient / forward, the
speed-up against old, the objective values and the gradients' largest difference between the arms
and to the float64 objective (in float32 the arms differ by their rounding: over 1,200 steps the
native step's float32 objective is the closer one to float64's).

Run (issue 23's measurement)::

    python benchmarks/bench_opt_ab.py --rev 83e04a0 --scenario paper_100v25 --repeats 5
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

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def export_old(rev: str, into: Path, packages=("swarm_env", "agents")) -> None:
    """``packages`` of ``rev`` as ``<name>_old`` in ``into`` (imports of each other renamed too)."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, *packages], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=tar, check=True)
    for name in packages:
        (into / name).rename(into / f"{name}_old")
    for name in packages:
        for f in (into / f"{name}_old").rglob("*.py"):
            text = f.read_text()
            text = re.sub(r"\bswarm_env\b", "swarm_env_old", text)
            text = re.sub(r"\b(from|import)\s+agents\b", r"\1 agents_old", text)
            f.write_text(text)


def _timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rev", default="83e04a0", help="the earlier commit")
    p.add_argument("--scenario", default="paper_100v25")
    p.add_argument("--mode", default="P2")
    p.add_argument("--order", type=int, default=15)
    p.add_argument("--dtype", default="float32")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        export_old(args.rev, Path(tmp))
        sys.path.insert(0, tmp)
        os.environ.setdefault("SWARM_SCENARIO_DIR", str(ROOT / "configs" / "scenarios"))
        opt_old = importlib.import_module("agents_old.optimizer")
        from agents import optimizer as opt_new
        from swarm_env.sim.kernels import native_step

        objs = {"old": opt_old.TrajectoryObjective(args.scenario, args.mode, 0, args.order, args.dtype),
                "new": opt_new.TrajectoryObjective(args.scenario, args.mode, 0, args.order, args.dtype)}
        arms = ["old", "torch step", "native step"]
        obj = objs["new"]
        guesses = dict(opt_new.heuristic_guesses(obj.scenario, obj.defender_pos.numpy(), args.order))
        x = obj.projection(guesses[f"shell r=2 arrive={max(3, args.order // 2)}"][:, 2:])

        def use(a: str):
            native_step.use_native_step(a == "native step")
            return objs["old" if a == "old" else "new"]

        times = {a: {"fwd": [], "grad": []} for a in arms}
        values = {}
        for a in arms:  # warm-up (the native builds, first-call costs)
            use(a).value_and_grad(x)
        for _ in range(args.repeats):
            for a in arms:
                o = use(a)
                tf, (j, _) = _timed(lambda: o.value(x))  # noqa: B023
                tg, (jg, g, _) = _timed(lambda: o.value_and_grad(x))  # noqa: B023
                times[a]["fwd"].append(tf)
                times[a]["grad"].append(tg)
                values[a] = (j, jg, g)
        native_step.use_native_step(True)
        # the float64 objective (native step; the torch step agrees with it to ~1e-12) as the yardstick
        j64, g64, _ = opt_new.TrajectoryObjective(args.scenario, args.mode, 0, args.order, "float64").value_and_grad(x)
        print(f"{args.scenario} {args.mode} order {args.order}, {args.dtype}, B = 1, {torch.get_num_threads()} thread(s), "
              f"{args.repeats} interleaved repeats, old = {args.rev}, load {os.getloadavg()[0]:.2f}")
        print("| arm | forward median (min) s | gradient median (min) s | gradient / forward | gradient speed-up vs old |")
        print("|---|---|---|---|---|")
        med = {a: {k: statistics.median(v) for k, v in t.items()} for a, t in times.items()}
        for a in arms:
            t = times[a]
            print(f"| {a} | {med[a]['fwd']:.3f} ({min(t['fwd']):.3f}) | {med[a]['grad']:.3f} ({min(t['grad']):.3f}) | "
                  f"{med[a]['grad'] / med[a]['fwd']:.2f} | {med['old']['grad'] / med[a]['grad']:.2f}x |")
        g_old = values["old"][2]
        print(f"float64 (native step): objective {j64:.9g}; gradient max |g| {np.abs(g64).max():.4g}")
        for a in arms:
            j, jg, g = values[a]
            print(f"{a}: objective {j:.9g} (with gradient {jg:.9g}; |J - J_float64| {abs(j - j64):.3g}); gradient max "
                  f"|g| {np.abs(g).max():.4g}, largest difference to old's relative to its max "
                  f"{np.abs(g - g_old).max() / np.abs(g_old).max():.3g}, to float64's {np.abs(g - g64).max() / np.abs(g64).max():.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
