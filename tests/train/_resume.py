"""The kill -9 / --resume check every trainer of the project must pass (a resumed run equals an
uninterrupted one: the same final weights and evaluation history)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch
import yaml

ROOT = Path(__file__).resolve().parents[2]


def _state(path: Path) -> dict:
    return torch.load(path, weights_only=True)["state_dict"]


def assert_kill9_resume_equals_uninterrupted(tmp_path: Path, config: dict[str, Any], kill_at: int = 2) -> None:
    """Train ``config`` to the end, and again killed with SIGKILL once checkpoint ``kill_at`` is
    indexed, then ``--resume``d: the two runs' ``policy.pt`` and evaluations must be equal."""
    cfg_file = tmp_path / "cfg.yaml"
    cfg_file.write_text(yaml.safe_dump(config))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "train", "train", "--config", str(cfg_file), "--no-progress"]
    subprocess.run([*cmd, "--out", str(tmp_path / "full")], check=True, cwd=ROOT, env=env, capture_output=True)
    run = tmp_path / "killed"
    proc = subprocess.Popen([*cmd, "--out", str(run)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    index = run / "checkpoints" / "checkpoint.json"
    t0 = time.time()
    while time.time() - t0 < 120:
        if index.exists() and json.loads(index.read_text())["timesteps"] >= kill_at:
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (run / "results.json").exists(), "the run finished before the kill"
    subprocess.run([sys.executable, "-m", "train", "train", "--resume", str(run), "--no-progress"], check=True,
                   cwd=ROOT, env=env, capture_output=True)
    a, b = _state(tmp_path / "full" / "policy.pt"), _state(run / "policy.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)
    ha = json.loads((tmp_path / "full" / "eval_history.json").read_text())
    hb = json.loads((run / "eval_history.json").read_text())
    assert [h["hvu_survival"] for h in ha] == [h["hvu_survival"] for h in hb]
