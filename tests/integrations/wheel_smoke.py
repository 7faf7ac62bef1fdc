"""Smoke test of the built wheel, as a new user meets it (``make wheel-smoke``).

Run by the interpreter of a fresh venv with only torch and the wheel installed, from an empty
folder outside the checkout: ``python - CHECKOUT < wheel_smoke.py``. ``CHECKOUT`` is only read
for the README's environment snippet; nothing is imported from it. Checks that the shipped
configs are found by name (scenarios, training and experiment configs), that the README's snippet
runs, that the Gymnasium env and the ParallelEnv step, and that ``swarm simulate`` runs.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import swarm_env
from swarm_env import hvu_defense_v0

t0 = time.perf_counter()
checkout = Path(sys.argv[1]).resolve()
for mod in (swarm_env, hvu_defense_v0):
    where = Path(mod.__file__).resolve()
    assert "site-packages" in where.parts and (checkout / "swarm_env") not in where.parents, (
        f"{mod.__name__} imported from {where}, not from an installed wheel")
assert Path.cwd().resolve() != checkout and checkout not in Path.cwd().resolve().parents

# named lookups find the package data
assert {"small_20v5", "paper_100v25", "paper_50v50"} <= set(swarm_env.available_scenarios()), swarm_env.available_scenarios()
from train.compare import load_compare_config  # noqa: E402
from train.config import load_train_config  # noqa: E402
from train.sweep import load_sweep_config  # noqa: E402

load_train_config("ppo_shared_small")
load_compare_config("compare_small")
load_sweep_config("sweep_tiny")

# the README's environment snippet, verbatim
readme = (checkout / "README.md").read_text()
snippet = re.search(r"## Environments\s+```python\n(.*?)```", readme, re.S).group(1)
exec(compile(snippet, "README.md (Environments)", "exec"), {})

# the native pair kernel builds from the wheel's C sources (into a fresh cache) where there is a C
# compiler, and gives the torch kernel's numbers
import os  # noqa: E402
import shutil  # noqa: E402

os.environ["SWARM_NATIVE_CACHE"] = tempfile.mkdtemp(prefix="swarm-native-smoke-")
import torch  # noqa: E402

from swarm_env.sim import kernels  # noqa: E402
from swarm_env.sim.kernels import native  # noqa: E402

if shutil.which("cc") or shutil.which("gcc"):
    assert native.status() == "in use", native.status()
    sim = swarm_env.Simulator(swarm_env.load_scenario("small_20v5", t_final=2.0), 2, seed=0, dtype=torch.float64)
    fast = sim.rollout(reset=True).hvu_q
    kernels.use_native_kernel(False)
    slow = sim.rollout(reset=True).hvu_q
    kernels.use_native_kernel(True)
    assert torch.allclose(fast, slow, rtol=1e-12, atol=1e-14)
shutil.rmtree(os.environ.pop("SWARM_NATIVE_CACHE"), ignore_errors=True)

# the faces step
env = gym.make("swarm_env/HVUDefense-v0", t_final=2.0)
obs, info = env.reset(seed=0)
assert env.observation_space.contains(obs)
obs, rew, term, trunc, info = env.step(env.action_space.sample())
assert isinstance(rew, float) and "hvu_q" in info
par = hvu_defense_v0.parallel_env(mode="P0", t_final=2.0)
obs, _ = par.reset(seed=0)
while par.agents:
    out = par.step({a: np.zeros(3, np.float32) for a in par.possible_agents})  # departed agents ignored
assert par.step({}) == ({}, {}, {}, {}, {})

# the command line, on a tiny budget
with tempfile.TemporaryDirectory() as tmp:
    swarm = Path(sys.executable).with_name("swarm")
    cmd = [str(swarm), "simulate", "--mode", "all", "--runs", "4", "--set", "t_final=2", "--out", f"{tmp}/sim"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    res = json.loads(Path(tmp, "sim", "results.json").read_text())
    assert set(res["results"]) == {"P0", "P1", "P2", "P3"}, res["results"].keys()

print(f"wheel smoke test passed in {time.perf_counter() - t0:.1f} s: swarm_env from {Path(swarm_env.__file__).parent}")
