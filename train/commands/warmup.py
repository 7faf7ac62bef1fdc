"""``swarm warmup``: build the environments' compiled decisions ahead, so that no process waits for them.

Example::

    swarm warmup                                   # small_20v5 in its own mode: ParallelEnv / AEC view and Gymnasium env
    swarm warmup --scenario all --mode all         # every shipped scenario in P0-P3
    swarm warmup --scenario paper_100v25 --mode P0 --face gym --env k_attackers=16

The ParallelEnv, its AEC view and the Gymnasium env step eagerly at once and switch to the compiled
decision when its ahead-of-time package is in the cache, built in a background process the first
time a configuration is stepped (docs/environments.md). This command builds those packages now, in
the foreground (minutes per configuration on CPU, with the whole error if one fails), so that every
later process loads them in milliseconds and runs compiled from its first step. One package per
configuration: scenario constants, mode, ``action_repeat``, the observation options (``--env``) and
the face's observation (the ParallelEnv and the AEC view share one, the Gymnasium env's global
state is another); whatever torch's thread count. The cache folder is
:func:`swarm_env.sim.compilation.compile_cache_dir` (``$TORCHINDUCTOR_CACHE_DIR``, else
``$XDG_CACHE_HOME/swarm_env/torchinductor``), subfolder ``aot``.
"""

from __future__ import annotations

import argparse

from ._args import MODES, add_set, load_scenario_set, parse_set, stderr_line

NAME = "warmup"
HELP = "Build the environments' compiled decisions ahead (once per configuration; later processes load them)."
SHIPPED = ("small_20v5", "paper_100v25", "paper_50v50")  # configs/scenarios
FACES = {"parallel": ("parallel_env", "the ParallelEnv and its AEC view"), "gym": ("gym", "the Gymnasium env")}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", action="append", metavar="NAME",
                   help=f"scenario name or YAML path, repeatable; 'all': {', '.join(SHIPPED)} (default: small_20v5)")
    p.add_argument("--mode", action="append", choices=[*MODES, "all"],
                   help="model mode, repeatable; 'all': P0-P3 (default: the scenario's own)")
    p.add_argument("--face", default="all", choices=[*FACES, "all"],
                   help="whose observation: parallel (the ParallelEnv and the AEC view), gym (the Gymnasium env)")
    p.add_argument("--env", dest="env_options", action="append", metavar="KEY=VALUE",
                   help="an environment option (action_repeat, k_attackers, k_defenders, shaping_attackers, ...), "
                        "the value read as YAML; repeatable")
    add_set(p)


def _configurations(args: argparse.Namespace) -> list[tuple[str, str | None, str]]:
    scenarios = args.scenario or ["small_20v5"]
    if "all" in scenarios:
        scenarios = [*SHIPPED, *(s for s in scenarios if s != "all" and s not in SHIPPED)]
    modes: list[str | None] = list(args.mode or [None])
    if "all" in modes:
        modes = list(MODES)
    faces = list(FACES) if args.face == "all" else [args.face]
    return [(s, m, f) for s in scenarios for m in modes for f in faces]


def run(args: argparse.Namespace) -> int:
    import os
    import time

    import numpy as np
    import torch

    from swarm_env.envs.gym_env import HVUDefenseGymEnv
    from swarm_env.envs.hvu_defense_v0 import parallel_env
    from swarm_env.sim import compilation

    torch.set_num_threads(1)  # a package serves every thread count; one thread builds as fast
    os.environ["SWARM_COMPILE_WAIT"] = "1"  # build here, in the foreground, not in a background process
    os.environ.pop("SWARM_NO_COMPILE", None)
    env_options = parse_set(args.env_options)
    if "compile" in env_options:
        raise ValueError("--env compile=...: warmup builds the compiled decision; leave compile out")
    where = compilation.compile_cache_dir() / "aot"
    failed = 0
    from swarm_env.sim.kernels import native

    for prefix, what in (("pairs", "native pair kernel"), ("step", "native step")):  # once per machine
        path = native.find_built(prefix)
        cached = path is not None
        if not cached:
            stderr_line(f"warmup: {what}: building (seconds) ...")
        t0 = time.perf_counter()
        try:
            path = path or native.build(prefix)
        except RuntimeError as exc:  # no compiler: the torch code runs (same results, slower)
            failed += 1
            print(f"{what}: FAILED: {exc}; the torch code runs instead", flush=True)
            continue
        print(f"{what}: {'cached already' if cached else f'built in {time.perf_counter() - t0:.0f} s'}: {path}", flush=True)
    stderr_line(f"warmup: packages in {where}")
    for scenario, mode, face in _configurations(args):
        sc, _ = load_scenario_set(scenario, args.overrides, **({"mode": mode} if mode else {}))
        kwargs = {**env_options, "scenario": sc, "compile": True}
        try:
            env = parallel_env(**kwargs) if face == "parallel" else HVUDefenseGymEnv(**kwargs)
        except TypeError as exc:  # an unknown --env option (named, with the known ones)
            raise ValueError(f"--env: {exc}") from None
        label = f"{env.scenario.name} {env.scenario.mode} ({FACES[face][1]})"
        core = env._core
        spec = env.simulator._decision_spec(env.config.action_repeat, core.readout("defenders" if face == "parallel"
                                                                                   else "global"))
        path = compilation._package_path(spec)
        cached = path is not None and path.exists()
        env.reset(seed=0)
        if not cached:
            stderr_line(f"warmup: {label}: building (minutes on CPU) ...")
        t0 = time.perf_counter()
        if face == "parallel":
            env.step({a: np.zeros(3, np.float32) for a in env.agents})
        else:
            env.step(np.zeros(env.action_space.shape, np.float32))
        dt = time.perf_counter() - t0
        if isinstance(compilation._decisions["fns"].get(spec), compilation.AotRunner):
            print(f"{label}: {'cached already' if cached else f'built in {dt:.0f} s'}: {path}", flush=True)
        else:
            failed += 1
            why = compilation._decisions["failed"] or "no ahead-of-time package could be built (see the warning above)"
            print(f"{label}: FAILED: {why}; this configuration runs through torch.compile or eagerly", flush=True)
        env.close()
    return 1 if failed else 0
