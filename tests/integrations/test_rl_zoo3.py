"""rl-zoo3 2.9: train a few thousand steps by the registered id with ``--gym-packages swarm_env``, then enjoy."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integrations
pytest.importorskip("rl_zoo3")

HYPER = """\
swarm_env/HVUDefense-v0:
  n_timesteps: 2048
  policy: MlpPolicy
  n_envs: 2
  n_steps: 256
  batch_size: 128
  n_epochs: 1
"""


def _zoo(script, *args, cwd):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", f"rl_zoo3.{script}", "--algo", "ppo", "--env", "swarm_env/HVUDefense-v0",
           "--gym-packages", "swarm_env", "--env-kwargs", "t_final:10.0", "dt:0.25", "action_repeat:2", "-f", "logs", "--device", "cpu", *args]
    res = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=300, check=False)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return res


def test_train_and_enjoy(tmp_path):
    (tmp_path / "hyper.yml").write_text(HYPER)
    _zoo("train", "--conf-file", "hyper.yml", "--eval-freq", "-1", "--seed", "0", cwd=tmp_path)
    run = tmp_path / "logs" / "ppo" / "swarm_env-HVUDefense-v0_1"
    assert (run / "swarm_env-HVUDefense-v0.zip").is_file()
    _zoo("enjoy", "--exp-id", "1", "-n", "30", "--no-render", cwd=tmp_path)
