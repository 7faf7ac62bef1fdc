"""Environment throughput: the ParallelEnv (B = 1), mpe2's simple_tag_v3, and the batched VecEnv.

Run (mpe2 lives in a separate venv that sees the project's packages; never a project dependency)::

    python3 -m venv .venv-bench
    echo "$PWD/.venv/lib/python3.11/site-packages" > .venv-bench/lib/python3.11/site-packages/main_venv.pth
    .venv-bench/bin/pip install 'mpe2==1.1.1'    # simple_tag_v3 (mpe2 1.2 renamed it simple_tag_v4)
    .venv-bench/bin/python benchmarks/bench_env.py            # add --json out.json for the numbers

Measured, all in the same process (so on the same machine load):

* ``ParallelEnv`` env-steps/s (decisions of 0.5 s = 10 physics steps) on ``small_20v5`` and
  ``paper_100v25``; agent-steps/s = env-steps/s x M (the learning defenders).
* mpe2 ``simple_tag_v3`` (continuous actions, 2 obstacles) with the same number of agents as our
  learning defenders (M) and as our simulated bodies (N + M); all its agents learn, so its
  agent-steps/s = env-steps/s x agents. One mpe2 env step is one physics step.
* ``HVUDefenseVecEnv`` (shared-policy layout) at B = 256: agent-steps/s = B x M / step time.
* The ParallelEnv as users meet it (the default: each decision one ``torch.compile``'d function with
  its readout, :meth:`swarm_env.Simulator.decide`) and eagerly (``compile=False``), with the first
  decision's wall time (the compilation; torch's on-disk cache, :func:`swarm_env.sim.compilation.compile_cache_dir`,
  makes a second run of the script compile faster: set ``TORCHINDUCTOR_CACHE_DIR`` to an empty
  folder for a cold compile).
* With ``--compile``: also the VecEnv with ``compile=True`` beside its eager row (``--vec-envs 0``
  skips the VecEnv).

Torch runs single-threaded by default (``--threads``): at B = 1 extra threads only add overhead.
``--vec-threads 2`` also measures the VecEnv with that many threads (the ratio is then printed
both against the one-thread ParallelEnv: each face at its best setting on a quiet machine).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

# the compiled rows measure the compiled decision from their first step: the build waits in this process
# (by default an environment steps eagerly while its package is built in the background)
os.environ.setdefault("SWARM_COMPILE_WAIT", "1")
from train.commands._args import HelpFormatter  # every option's default in --help

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _timeit(step, min_time: float, min_iters: int) -> tuple[float, int]:
    """Seconds per call of ``step`` (after 2 warm-up calls)."""
    step()
    step()
    n, t0 = 0, time.perf_counter()
    while n < min_iters or time.perf_counter() - t0 < min_time:
        step()
        n += 1
    return (time.perf_counter() - t0) / n, n


def _first_call(step) -> float:
    """Wall time of the first call of ``step`` (for compile=True: the compilation)."""
    t0 = time.perf_counter()
    step()
    return time.perf_counter() - t0


def bench_parallel(scenario: str, min_time: float, compile: bool | None = None) -> dict:
    """The ParallelEnv; ``compile=None`` is the default (compiled unless SWARM_NO_COMPILE is set)."""
    from swarm_env.hvu_defense_v0 import parallel_env

    env = parallel_env(scenario=scenario, mode="P2", compile=compile)
    compile = env.config.compile
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    m = len(env.possible_agents)

    def step():
        if not env.agents:
            env.reset()
        env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents})

    first = _first_call(step)
    sec, n = _timeit(step, min_time, 5)
    row = {"env": f"ParallelEnv {scenario}" + (" (default, compiled)" if compile else " compile=False"),
           "agents": m, "env_steps_per_s": 1 / sec, "compiled": compile,
           "agent_steps_per_s": m / sec, "physics_steps_per_env_step": env.config.action_repeat, "iters": n}
    if compile:
        row["compile_s"] = first
    return row


def bench_mpe(n_agents: int, min_time: float) -> dict | None:
    try:
        import mpe2
    except ImportError:
        return None
    try:  # mpe2 <= 1.1; 1.2 renamed it simple_tag_v4
        simple_tag_v3 = importlib.import_module("mpe2.simple_tag_v3")
    except ImportError:
        print("mpe2 has no simple_tag_v3 (mpe2 >= 1.2 ships simple_tag_v4): pip install 'mpe2==1.1.1' in the "
              "benchmark venv for the comparison", file=sys.stderr)
        return None
    n_good = max(1, n_agents // 5)
    n_adv = n_agents - n_good
    env = simple_tag_v3.parallel_env(num_good=n_good, num_adversaries=n_adv, num_obstacles=2, max_cycles=10**9,
                                     continuous_actions=True)
    env.reset(seed=0)
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(i)

    def step():
        if not env.agents:
            env.reset()
        env.step({a: env.action_space(a).sample() for a in env.agents})

    sec, n = _timeit(step, min_time, 3)
    version = getattr(mpe2, "__version__", None) or _dist_version("mpe2")
    return {"env": f"mpe2 {version} simple_tag_v3 ({n_good} good + {n_adv} adv)", "agents": n_agents, "env_steps_per_s": 1 / sec,
            "agent_steps_per_s": n_agents / sec, "physics_steps_per_env_step": 1, "iters": n}


def _dist_version(name: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "?"


def bench_vec(scenario: str, n_envs: int, min_time: float, compile: bool = False, threads: int | None = None) -> dict:
    """The SB3 VecEnv (``compile=False`` unless asked: its compiled row needs ``--compile``)."""
    import torch

    from swarm_env.envs.vec_env import HVUDefenseVecEnv

    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        return _bench_vec(HVUDefenseVecEnv, scenario, n_envs, min_time, compile, torch.get_num_threads())
    finally:
        torch.set_num_threads(before)


def _bench_vec(cls, scenario: str, n_envs: int, min_time: float, compile: bool, threads: int) -> dict:
    venv = cls(n_envs, layout="shared", scenario=scenario, mode="P2", compile=compile)
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    acts = rng.uniform(-1, 1, (venv.num_envs, 3)).astype(np.float32)

    def step():
        venv.step(acts)

    first = _first_call(step)
    sec, n = _timeit(step, min_time, 3)
    row = {"env": f"VecEnv {scenario} B={n_envs}" + (" compile" if compile else " compile=False") + (f" {threads} threads" if threads > 1 else ""),
           "agents": venv.num_envs, "threads": threads,
           "env_steps_per_s": 1 / sec, "agent_steps_per_s": venv.num_envs / sec,
           "physics_steps_per_env_step": venv.config.action_repeat, "iters": n}
    if compile:
        row["compile_s"] = first
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=HelpFormatter)
    p.add_argument("--min-time", type=float, default=3.0, help="seconds per measurement")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--vec-envs", type=int, default=256)
    p.add_argument("--vec-threads", type=int, default=None,
                   help="also measure the VecEnv with this many torch threads (e.g. 2, the cores of the machine)")
    p.add_argument("--compile", action="store_true",
                   help="also measure the VecEnv with compile=True (and its compile time)")
    p.add_argument("--scenarios", nargs="+", default=["small_20v5", "paper_100v25"])
    p.add_argument("--json", default=None, help="also write the rows as JSON here")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    from swarm_env import load_scenario

    rows = []
    for sc_name in args.scenarios:
        sc = load_scenario(sc_name)
        eager = bench_parallel(sc_name, args.min_time, compile=False)
        rows.append(eager)
        comp = bench_parallel(sc_name, args.min_time)  # the default
        if comp["compiled"]:
            comp["speedup_vs_eager"] = comp["agent_steps_per_s"] / eager["agent_steps_per_s"]
            rows.append(comp)
        else:
            comp = None  # SWARM_NO_COMPILE: the default is the eager row
        for n in sorted({sc.n_defenders, sc.n_attackers + sc.n_defenders}):
            r = bench_mpe(n, args.min_time)
            if r is None:
                print("mpe2 is not installed: see this script's docstring (a separate .venv-bench; never a "
                      "dependency of the project)", file=sys.stderr)
                break
            r["compare_to"] = eager["env"]
            r["ours_per_agent_step_speedup"] = eager["agent_steps_per_s"] / r["agent_steps_per_s"]
            if comp is not None:
                r["compiled_per_agent_step_speedup"] = comp["agent_steps_per_s"] / r["agent_steps_per_s"]
            rows.append(r)
        if args.vec_envs <= 0:
            continue
        ours = comp or eager
        vec = bench_vec(sc_name, args.vec_envs, args.min_time)
        vec["speedup_per_agent_step_vs_parallel"] = vec["agent_steps_per_s"] / eager["agent_steps_per_s"]
        rows.append(vec)
        if args.vec_threads and args.vec_threads != args.threads:
            tvec = bench_vec(sc_name, args.vec_envs, args.min_time, threads=args.vec_threads)
            tvec["speedup_per_agent_step_vs_parallel"] = tvec["agent_steps_per_s"] / eager["agent_steps_per_s"]
            rows.append(tvec)
        if args.compile:
            cvec = bench_vec(sc_name, args.vec_envs, args.min_time, compile=True)
            cvec["speedup_vs_eager"] = cvec["agent_steps_per_s"] / vec["agent_steps_per_s"]
            cvec["speedup_per_agent_step_vs_parallel_compiled"] = cvec["agent_steps_per_s"] / ours["agent_steps_per_s"]
            rows.append(cvec)

    print(f"torch {torch.__version__}, {args.threads} thread(s); ParallelEnv/VecEnv mode P2; env step = one decision")
    print(f"| {'environment':<44} | {'agents':>6} | {'env-steps/s':>11} | {'agent-steps/s':>13} | note |")
    print(f"|{'-' * 46}|{'-' * 8}|{'-' * 13}|{'-' * 15}|------|")
    for r in rows:
        notes = []
        if "ours_per_agent_step_speedup" in r:
            notes.append(f"ours / this per agent-step: {r['ours_per_agent_step_speedup']:.2f}x compile=False")
            if "compiled_per_agent_step_speedup" in r:
                notes[-1] += f", {r['compiled_per_agent_step_speedup']:.2f}x default (compiled)"
        if "speedup_per_agent_step_vs_parallel" in r:
            notes.append(f"{r['speedup_per_agent_step_vs_parallel']:.1f}x the eager ParallelEnv per agent-step")
        if "speedup_vs_eager" in r:
            notes.append(f"{r['speedup_vs_eager']:.2f}x eager; first decision (compile) {r['compile_s']:.1f} s")
        if "speedup_per_agent_step_vs_parallel_compiled" in r:
            notes.append(f"{r['speedup_per_agent_step_vs_parallel_compiled']:.1f}x the compiled ParallelEnv per agent-step")
        note = "; ".join(notes)
        print(f"| {r['env']:<44} | {r['agents']:>6} | {r['env_steps_per_s']:>11.1f} | {r['agent_steps_per_s']:>13.0f} | {note} |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
