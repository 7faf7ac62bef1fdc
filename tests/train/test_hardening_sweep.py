"""Hardening of ``swarm sweep`` (issue 14): workers die with their driver, one sweep per folder."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from train.sweep import load_sweep_config, run_sweep

ROOT = Path(__file__).resolve().parents[2]


def sleepy(job):
    """A python job that records its worker's pid and then runs for a long time."""
    Path(job["params"]["arg.dir"], f"{os.getpid()}.pid").write_text(str(os.getpid()))
    time.sleep(600)
    return {"hvu_survival": {"mean": 0.5, "lo": 0.5, "hi": 0.5}, "mode": "P0", "runs": 1}


def quick(job):
    return {"hvu_survival": {"mean": 0.5, "lo": 0.4, "hi": 0.6}, "mode": "P0", "runs": 10}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie waiting for its (init) reaper is dead
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="kill -9 and /proc semantics tested on Linux")
def test_kill_9_of_the_driver_takes_its_pool_workers_with_it(tmp_path):
    pids_dir = tmp_path / "pids"
    pids_dir.mkdir()
    cfg = {"name": "sleepy", "base": {"kind": "python", "function": "tests.train.test_hardening_sweep:sleepy"},
           "grid": {"arg.dir": [str(pids_dir)], "arg.i": [0, 1]}, "execution": {"workers": 2}}
    path = tmp_path / "sleepy.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # its own session, so that a failing test can clean up the whole group
    proc = subprocess.Popen([sys.executable, "-m", "train", "sweep", "--config", str(path), "--out",
                             str(tmp_path / "out")], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(workers) < 2:
            workers = [int(p.stem) for p in pids_dir.glob("*.pid")]
            time.sleep(0.05)
        assert len(workers) == 2, "the workers never started their jobs"
        assert all(_alive(p) for p in workers)
        os.kill(proc.pid, signal.SIGKILL)  # the driver only, not its process group
        proc.wait()
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.1)
        assert not [p for p in workers if _alive(p)], "pool workers outlived their killed driver"
    finally:  # whatever is left of the group (the workers, should the test fail)
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()


def _python_sweep(**extra):
    cfg = {"name": "q", "base": {"kind": "python", "function": "tests.train.test_hardening_sweep:quick"},
           "grid": {"arg.x": [1, 2]}, "execution": {"workers": 1}}
    cfg.update(extra)
    return load_sweep_config(cfg)


def test_a_different_sweep_on_an_existing_folder_is_refused_before_anything_is_written(tmp_path):
    out = tmp_path / "out"
    run_sweep(_python_sweep(), out, log=lambda s: None, summary=False)
    before = {f: (out / f).read_bytes() for f in ("config.yaml", "command.txt", "versions.json", "results.csv")}
    # same columns, other jobs: would have appended to the table and pooled in the summary
    with pytest.raises(ValueError, match=r"holds another sweep.*grid"):
        run_sweep(_python_sweep(grid={"arg.x": [3, 4]}), out, log=lambda s: None, summary=False, argv=["x", "y"])
    # other columns: the table refuses, and config.yaml / command.txt / versions.json are not rewritten first
    (out / "config.yaml").unlink()
    before.pop("config.yaml")
    with pytest.raises(ValueError, match="other columns"):
        run_sweep(_python_sweep(grid={"arg.y": [1]}), out, log=lambda s: None, summary=False, argv=["x", "y"])
    assert not (out / "config.yaml").exists()
    assert {f: (out / f).read_bytes() for f in before} == before
    # the same sweep again (other execution settings are fine): nothing left to run
    res = run_sweep(_python_sweep(execution={"workers": 2}), out, log=lambda s: None, summary=False)
    assert (res["skipped"], res["ran"]) == (2, 0)


def test_the_run_folder_lock_is_shared_and_exclusive(tmp_path):
    from train.runs import lock_run_dir

    with lock_run_dir(tmp_path / "out", "sweep", ".sweep.lock"), pytest.raises(ValueError, match="another sweep"):
        run_sweep(_python_sweep(), tmp_path / "out", log=lambda s: None, summary=False)
