"""The first minutes of an environment: the first step with an empty cache, then the steady rate.

Run::

    python benchmarks/bench_first_step.py --scenario small_20v5 --seconds 120

Each face (the ParallelEnv, the Gymnasium env, the AEC view) runs in a fresh Python process whose
caches are empty (``XDG_CACHE_HOME`` is a new temporary folder and ``TORCHINDUCTOR_CACHE_DIR`` is
unset, so nothing built by an earlier process is found). That process times the import, the
construction, ``reset`` and the first ``step`` of the default environment (which steps eagerly while
its compiled decision is built in the background), then steps it continuously (random actions,
``--seed``) for ``--seconds`` and reports its decisions/s per window and when it switched to the
compiled decision. The last part is a same-process A/B: the switched default environment against a
``compile=False`` one and (once it has switched) a ``compile=True`` one, interleaved in ``--rounds`` rounds of ``--round-steps`` steps each, so the ratio
holds on a loaded machine. Agent-steps/s = env-steps/s x the number of learning defenders.

The numbers quoted in docs/benchmarks.md come from this script, with the load beside them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_CHILD = r"""
import json, os, sys, time
t0 = time.perf_counter()
import numpy as np
import swarm_env
from swarm_env.envs import hvu_defense_v0
from swarm_env.sim import compilation
import torch
t_import = time.perf_counter() - t0
args = json.loads(sys.argv[1])
face, scenario, seconds, seed = args["face"], args["scenario"], args["seconds"], args["seed"]
torch.set_num_threads(args["threads"])
rng = np.random.default_rng(seed)

def make(compile_):
    if face == "gym":
        import gymnasium
        return gymnasium.make(swarm_env.ENV_ID, scenario=scenario, compile=compile_)
    if face == "aec":
        return hvu_defense_v0.env(scenario=scenario, compile=compile_)
    return hvu_defense_v0.parallel_env(scenario=scenario, compile=compile_)

class Stepper:
    # one face behind one interface: step() advances one decision (all agents), resetting at the end
    def __init__(self, env):
        self.env, self.n_agents, self.steps = env, 0, 0
        self.reset()
    def reset(self):
        self.steps_in_episode = 0
        if face == "gym":
            self.env.reset(seed=seed)
            self.n_agents = self.env.unwrapped.scenario.n_defenders
        else:
            self.env.reset(seed=seed)
            self.n_agents = len(self.env.agents)
    def step(self):
        e = self.env
        u = ACTIONS[self.steps % len(ACTIONS)]  # drawn ahead: the loop times the environment, not the sampling
        if face == "gym":
            _, _, term, trunc, _ = e.step(u.reshape(-1))
            done = term or trunc
        elif face == "aec":
            done = False
            for _ in range(len(e.agents)):
                a = e.agent_selection
                _, _, term, trunc, _ = e.last()
                e.step(None if (term or trunc) else u[int(a.rsplit("_", 1)[1])])
            done = not e.agents
        else:
            _, _, term, trunc, _ = e.step({a: u[int(a.rsplit("_", 1)[1])] for a in e.agents})
            done = not e.agents
        self.steps += 1
        if done:
            self.reset()

from swarm_env.sim.scenario import load_scenario
M = load_scenario(scenario).n_defenders
ACTIONS = [rng.uniform(-1, 1, (M, 3)).astype(np.float32) for _ in range(64)]
out = {"face": face, "import_s": t_import}
t = time.perf_counter(); env = make(True); out["construct_s"] = time.perf_counter() - t
t = time.perf_counter(); s = Stepper(env); out["reset_s"] = time.perf_counter() - t
t = time.perf_counter(); s.step(); out["first_step_s"] = time.perf_counter() - t
out["n_agents"] = s.n_agents
windows, switched_at, start = [], None, time.perf_counter()
w0, n0 = start, s.steps
while time.perf_counter() - start < seconds:
    s.step()
    now = time.perf_counter()
    if switched_at is None and compilation.decision_counts()["switched"]:
        switched_at = now - start
    if now - w0 >= 10.0:
        windows.append(round((s.steps - n0) / (now - w0), 2)); w0, n0 = now, s.steps
out["windows_steps_per_s"] = windows
out["switched_after_s"] = switched_at
out["counts"] = compilation.decision_counts()
eager = Stepper(make(False))
arms = [("default", s), ("eager", eager)]
if out["switched_after_s"] is not None:  # a compile=True env now loads the package the default one switched to
    arms.append(("compiled", Stepper(make(True))))
rates = {name: [] for name, _ in arms}
for _ in range(args["rounds"]):
    for name, st in arms:
        t = time.perf_counter()
        for _ in range(args["round_steps"]):
            st.step()
        rates[name].append(args["round_steps"] / (time.perf_counter() - t))
out["ab_steps_per_s"] = {k: float(np.median(v)) for k, v in rates.items()}
out["ab_ratio_default_over_eager"] = out["ab_steps_per_s"]["default"] / out["ab_steps_per_s"]["eager"]
out["agent_steps_per_s"] = {k: v * s.n_agents for k, v in out["ab_steps_per_s"].items()}
out["load_end"] = os.getloadavg()[0]
print("RESULT " + json.dumps(out))
"""


def run_face(face: str, args: argparse.Namespace) -> dict:
    with tempfile.TemporaryDirectory(prefix="swarm-first-step-") as cache:
        env = {k: v for k, v in os.environ.items() if k not in ("TORCHINDUCTOR_CACHE_DIR", "SWARM_COMPILE_WAIT",
                                                                  "SWARM_NO_COMPILE")}
        env["XDG_CACHE_HOME"] = cache
        env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
        load = os.getloadavg()[0]
        spec = {"face": face, "scenario": args.scenario, "seconds": args.seconds, "seed": args.seed,
                "threads": args.threads, "rounds": args.rounds, "round_steps": args.round_steps}
        proc = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(spec)], env=env, capture_output=True,
                              text=True, cwd=cache)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not lines:
            raise SystemExit(f"{face}: the child failed (rc {proc.returncode}):\n{proc.stderr[-3000:]}")
        out = json.loads(lines[-1][len("RESULT "):])
        out["load_start"] = load
        return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--faces", nargs="+", default=["parallel", "gym", "aec"], choices=["parallel", "gym", "aec"])
    ap.add_argument("--scenario", default="small_20v5")
    ap.add_argument("--seconds", type=float, default=120.0, help="continuous stepping before the A/B")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--round-steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="write the rows here too")
    args = ap.parse_args(argv)
    rows = []
    for face in args.faces:
        r = run_face(face, args)
        rows.append(r)
        sw = "not yet" if r["switched_after_s"] is None else f"{r['switched_after_s']:.0f} s"
        print(f"{face:8s} import {r['import_s']:.2f} s, construct {r['construct_s']:.2f} s, reset {r['reset_s']:.2f} s, "
              f"first step {r['first_step_s']:.3f} s; switched to compiled after {sw}; "
              f"then {r['agent_steps_per_s']['default']:,.0f} agent-steps/s vs eager "
              f"{r['agent_steps_per_s']['eager']:,.0f} ({r['ab_ratio_default_over_eager']:.2f}x)"
              + (f" and compiled {r['agent_steps_per_s']['compiled']:,.0f}" if "compiled" in r["agent_steps_per_s"] else "")
              + "; "
              f"windows {r['windows_steps_per_s']}; load {r['load_start']:.1f}-{r['load_end']:.1f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
