"""Every size the command line or a config takes has an upper bound, checked before anything is allocated
(issue 24 item 6): each oversized argument below ends in one line on stderr naming it, exit code 2, without
torch imported (so the answer comes in about a second, not after minutes or a MemoryError)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from train import limits

ROOT = Path(__file__).resolve().parents[2]

# what the child runs: the command line, then whether torch was imported on the way to the error
_CHILD = ("import json, sys; from train.cli import main; rc = main(sys.argv[1:]); "
          "print(json.dumps({'rc': rc, 'torch': 'torch' in sys.modules}))")

CASES = [
    (["evaluate", "--controller", "stationary", "--scenario", "small_20v5", "--heldout-layouts", "100000000"],
     "--heldout-layouts 100000000"),
    (["evaluate", "--controller", "stationary", "--scenario", "small_20v5", "--runs", "1000000000000"],
     "--runs 1000000000000"),
    (["simulate", "--runs", "1000000000000"], "--runs 1000000000000"),
    (["render", "--size", "100000", "100000"], "--size"),
    (["render", "--size", "8192", "8192"], "--size 8192 8192"),
    (["render", "--out", "/proc/swarm_render_probe.gif"], "--out /proc/swarm_render_probe.gif"),
    (["render", "--fps", "100000"], "--fps"),
    (["render", "--max-frames", "100000000"], "--max-frames"),
    (["train", "--config", "ppo_shared_small", "--set", "policy.net_arch=[100000,100000]"],
     "--set policy.net_arch=[100000,100000]"),
    (["train", "--config", "ppo_shared_small", "--set", "n_envs=100000000"], "--set n_envs=100000000"),
    (["train", "--config", "ppo_shared_small", "--set", "eval.episodes=100000000"], "--set eval.episodes=100000000"),
    (["train", "--config", "apg_small", "--set", "apg.layouts=100000000"], "--set apg.layouts=100000000"),
    (["train", "--config", "ppo_shared_small", "--threads", "100000"], "--threads"),
    (["optimize", "--order", "100000", "--out", "runs/never"], "--order"),
    (["optimize", "--iters", "100000000000", "--out", "runs/never"], "--iters"),
    (["simulate", "--threads", "100000"], "--threads"),
    (["evaluate", "--controller", "stationary", "--threads", "100000"], "--threads"),
    (["compare", "--config", "compare_small", "--threads", "100000"], "--threads"),
    (["sweep", "--config", "sweep_tiny", "--workers", "100000"], "--workers"),
    (["sweep", "--config", "sweep_tiny", "--threads", "100000"], "--threads"),
    (["sweep", "--config", "sweep_tiny", "--max-retries", "100000"], "--max-retries"),
    (["sweep", "--config", "sweep_tiny", "--set", "replicates=100000000"], "sweep sweep_tiny: 800,000,000 jobs"),
    (["sweep", "--config", "sweep_tiny", "--set", "grid={lambda_ratio: [" + ", ".join(map(str, range(1, 1001)))
      + "], sigma_ratio: [" + ", ".join(map(str, range(1, 1001))) + "]}"], "jobs"),
]


@pytest.mark.parametrize(("argv", "needle"), CASES, ids=[" ".join(a)[:60] for a, _ in CASES])
def test_each_size_is_refused_in_one_line_before_torch(tmp_path, argv, needle):
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", _CHILD, *argv], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "HOME": str(tmp_path)})
    wall = time.perf_counter() - t0
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert needle in lines[0] and "error" in lines[0], lines[0]
    assert "Traceback" not in p.stderr
    if p.returncode == 0:  # main returned (no argparse exit): its code, and whether torch was imported
        out = json.loads(p.stdout.strip().splitlines()[-1])
        assert out == {"rc": 2, "torch": False}, out
    else:
        assert p.returncode == 2  # argparse's usage error
    assert not list(tmp_path.glob("runs")), "a refused size wrote a run folder"
    # about a second on a quiet machine; generous here for a loaded test machine (the torch-free path is
    # what makes it fast, asserted above)
    assert wall < 30, wall


def test_memory_message_names_the_estimate_and_the_bound(monkeypatch):
    monkeypatch.setattr(limits, "machine_memory", lambda: 16 * 2**30)
    with pytest.raises(limits.SizeError, match=r"--runs 10: would need ~20 GiB for the batch \(this machine has "
                                               r"16 GiB\); at most 8"):
        limits.check_memory("--runs 10", 10, 2 * 2**30, "the batch")
    limits.check_memory("--runs 8", 8, 2 * 2**30, "the batch")  # fits: no error
    with pytest.raises(limits.SizeError, match="not even one fits: choose fewer"):
        limits.check_memory("--set policy.net_arch=[1]", 1, 32 * 2**30, "the networks", fix="choose fewer")


def test_sweep_job_count_is_bounded_without_forming_the_grid():
    from train.sweep import load_sweep_config

    big = "grid={lambda_ratio: [" + ", ".join(map(str, range(2000))) + "], sigma_ratio: [" + ", ".join(
        map(str, range(2000))) + "]}"
    t0 = time.perf_counter()
    with pytest.raises(limits.SizeError, match=r"16,000,000 jobs \(2 variant\(s\) x 4,000,000 point\(s\) x 2 replicate"):
        load_sweep_config("sweep_tiny", [big])
    assert time.perf_counter() - t0 < 10
