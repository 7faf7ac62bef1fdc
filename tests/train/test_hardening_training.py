"""Hardening of ``swarm train`` run folders (issue 14).

Resuming a finished run is harmless; nothing read back from a run folder can run code (hostile
files whose payload would create a marker file); run folders are locked; a resume after a kill
drops the discarded segment (evaluations, TensorBoard steps, temporary files); a corrupt
checkpoint index is a one-line error.
"""

from __future__ import annotations

import base64
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from collections import Counter
from pathlib import Path

import pytest
import yaml

from train.cli import main
from train.config import load_train_config
from train.trainers import train

from .trainers.test_sb3 import TINY as TRAIN_TINY

ROOT = Path(__file__).resolve().parents[2]
TINY = {**TRAIN_TINY, "eval": {"freq": 160, "episodes": 4}}


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """A finished tiny run (checkpoints at 160, 320, 480), copied fresh for each test."""
    out = tmp_path_factory.mktemp("hardening") / "run"
    train(load_train_config(TINY), out, progress=False)
    return out


@pytest.fixture
def run(finished, tmp_path):
    dst = tmp_path / "run"
    shutil.copytree(finished, dst)
    return dst


def _read(path: Path):
    return json.loads(path.read_text())


class _Payload:
    """Unpickling this runs code: it creates the marker file."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').close()",))


def _hostile_pickle(marker: Path) -> bytes:
    return pickle.dumps(_Payload(marker))


def _hostile_sb3_zip(path: Path, marker: Path) -> None:
    """An SB3 model zip whose ``data`` entry carries a cloudpickle payload (SB3 deserialises it on load)."""
    entry = {":type:": "<class 'object'>", ":serialized:": base64.b64encode(_hostile_pickle(marker)).decode()}
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps({"policy_class": entry, "observation_space": entry, "action_space": entry}))
        z.writestr("_stable_baselines3_version", "2.9.2")


# -- 1. resuming a finished run ------------------------------------------------------------------
def test_resuming_a_finished_run_twice_changes_nothing(run, capsys):
    index = (run / "checkpoints" / "checkpoint.json").read_bytes()
    history = (run / "eval_history.json").read_bytes()
    ckpts = sorted(p.name for p in (run / "checkpoints").iterdir())
    for _ in range(2):
        assert main(["train", "--resume", str(run), "--no-progress"]) == 0
        assert "finished" in capsys.readouterr().out
    assert (run / "checkpoints" / "checkpoint.json").read_bytes() == index
    assert (run / "eval_history.json").read_bytes() == history
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ckpts
    assert 0 not in [h["timesteps"] for h in _read(run / "eval_history.json")]


def test_a_run_killed_during_its_final_evaluation_runs_only_that(run, capsys):
    (run / "results.json").unlink()
    hist = _read(run / "eval_history.json")
    (run / "eval_history.json").write_text(json.dumps(hist[:-1]))  # the final evaluation never finished
    index = _read(run / "checkpoints" / "checkpoint.json")
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0
    assert [h["timesteps"] for h in _read(run / "eval_history.json")] == [160, 320, 480, 480]
    assert _read(run / "checkpoints" / "checkpoint.json")["timesteps"] == index["timesteps"] == 480
    assert _read(run / "results.json")["timesteps"] == 480
    assert main(["train", "--resume", str(run), "--no-progress"]) == 0  # and now it is finished
    assert [h["timesteps"] for h in _read(run / "eval_history.json")] == [160, 320, 480, 480]


def test_pruning_keeps_checkpoints_by_timestep_and_never_the_indexed_one(tmp_path):
    from train.runs import Checkpoints

    ck = Checkpoints(tmp_path, keep=2)
    for n in (9_000_000_000_000, 5, 7, 3):  # names sort as 5 < 7 < 9e12, timesteps too; then a lower one
        ck.write(n, lambda p: p.write_bytes(b"x"))
    names = sorted(p.name for p in (tmp_path / "checkpoints").glob("ckpt_*"))
    assert _read(tmp_path / "checkpoints" / "checkpoint.json")["timesteps"] == 3
    assert f"ckpt_{3:012d}_state.pt" in names  # the indexed checkpoint survives its own pruning


# -- 2. no code execution from a run folder -------------------------------------------------------
def test_a_hostile_sb3_zip_never_runs(run, tmp_path, capsys):
    from stable_baselines3 import PPO

    from agents.policy import PolicyController

    live = tmp_path / "live_marker"
    _hostile_sb3_zip(tmp_path / "probe.zip", live)
    with pytest.raises(Exception):  # noqa: B017 (any failure: what matters is that the payload ran)
        PPO.load(tmp_path / "probe.zip")
    assert live.exists(), "the test payload is not live: SB3 did not run it"

    marker = tmp_path / "marker"
    for name in ("model.zip", "best_model.zip"):
        _hostile_sb3_zip(run / name, marker)
    ctrl = PolicyController.load(run)  # the project's own policy.pt, the zips are never opened
    PolicyController.load(run / "model.zip")
    assert main(["evaluate", "--controller", str(run), "--scenario", "small_20v5", "--runs", "2",
                 "--set", "t_final=2"]) == 0
    assert ctrl.model is not None
    for f in ("policy.pt", "best_policy.pt"):
        (run / f).unlink()
    assert main(["evaluate", "--controller", str(run / "model.zip"), "--scenario", "small_20v5", "--runs", "2"]) == 2
    err = capsys.readouterr().err
    assert "swarm evaluate: error:" in err and "trust_sb3_zip" in err
    assert not marker.exists()


def test_hostile_statistics_and_checkpoints_never_run(run, tmp_path, capsys):
    import torch

    from agents.policy import PolicyController

    marker = tmp_path / "marker"
    meta = _read(run / "checkpoints" / "checkpoint.json")
    (run / "checkpoints" / meta["vecnormalize"]).write_bytes(_hostile_pickle(marker))
    over = ["--set", "total_timesteps=640"]
    assert main(["train", "--resume", str(run), "--no-progress", *over]) == 2
    assert "VecNormalize statistics" in capsys.readouterr().err
    for name in ("vecnormalize.npz", "best_vecnormalize.npz"):  # an object array inside a real npz
        import numpy as np

        np.save(run / "x.npy", np.array([_Payload(marker)], dtype=object), allow_pickle=True)
        with zipfile.ZipFile(run / name, "w") as z:
            z.write(run / "x.npy", "obs_mean.npy")
    with pytest.raises(ValueError, match="pickled Python objects"):
        PolicyController.load(run)
    shutil.copy(run / "checkpoints" / meta["vecnormalize"].replace(str(meta["timesteps"]).zfill(12), f"{320:012d}"),
                run / "checkpoints" / meta["vecnormalize"])
    key = "state" if "state" in meta else "model"
    torch.save({"x": _Payload(marker)}, run / "checkpoints" / meta[key])
    assert main(["train", "--resume", str(run), "--no-progress", *over]) == 2
    assert "cannot load the checkpoint" in capsys.readouterr().err
    torch.save({"x": _Payload(marker)}, run / "policy.pt")
    with pytest.raises(ValueError, match="not a policy file"):
        PolicyController.load(run / "policy.pt")
    assert not marker.exists()


# -- 4. locked run folders --------------------------------------------------------------------------
def test_a_second_training_on_a_running_folder_fails_clearly(tmp_path, capsys):
    cfg = tmp_path / "long.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "total_timesteps": 10_000_000, "checkpoint": {"freq": 32}}))
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "train", "train", "--config", str(cfg), "--out", str(out),
                             "--no-progress"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not (out / "checkpoints" / "checkpoint.json").exists():
            time.sleep(0.05)
        assert proc.poll() is None, "the first training ended early"
        # a process of its own with a time limit (without the lock it would train on beside the first)
        second = subprocess.run([sys.executable, "-m", "train", "train", "--resume", str(out), "--no-progress"],
                                cwd=ROOT, env=env, capture_output=True, text=True, timeout=90)
        assert second.returncode == 2 and "another training run is writing to this folder" in second.stderr
        assert main(["train", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 2
        assert "another training run is writing to this folder" in capsys.readouterr().err
        assert _read(out / "versions.json")["seed"] == 0 and yaml.safe_load((out / "config.yaml").read_text())
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


# -- 7. kill and resume -----------------------------------------------------------------------------
def _scalar_steps(tb: Path) -> dict[str, list[int]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    (folder,) = [p for p in tb.iterdir() if p.is_dir()]
    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [e.step for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_resume_after_a_kill_drops_the_discarded_segment(run):
    steps_before = _scalar_steps(run / "tb")
    history_before = [h["timesteps"] for h in _read(run / "eval_history.json")]
    # the kill: after the checkpoint at 320 and the evaluation at 480, during the checkpoint write at 480
    cdir = run / "checkpoints"
    meta = _read(cdir / "checkpoint.json")
    meta = {k: v.replace(f"{480:012d}", f"{320:012d}") if isinstance(v, str) else v for k, v in meta.items()}
    meta["timesteps"] = 320
    (cdir / "checkpoint.json").write_text(json.dumps(meta))
    (run / "results.json").unlink()
    hist = _read(run / "eval_history.json")
    (run / "eval_history.json").write_text(json.dumps(hist[:-1]))  # [160, 320, 480]
    stale = [cdir / ".checkpoint.json.k2j3h.tmp", run / ".model.zip.abc.tmp"]
    for f in stale:
        f.write_bytes(b"half a file")
    res = train(load_train_config(TINY), run, resume=True, progress=False)
    assert res["resumed_from"] == 320 and res["timesteps"] == 480
    assert [h["timesteps"] for h in _read(run / "eval_history.json")] == history_before == [160, 320, 480, 480]
    assert not [f for f in stale if f.exists()]
    after = _scalar_steps(run / "tb")
    assert after["eval/hvu_survival"] == steps_before["eval/hvu_survival"] == [160, 320, 480, 480]
    for tag, steps in after.items():  # no step logged twice (episode statistics may differ after a restart)
        assert steps == sorted(steps) and not Counter(steps) - Counter(steps_before[tag]), tag
    best = _read(run / "best.json")
    assert best["timesteps"] in (160, 320, 480)


# -- 9. one-line errors -------------------------------------------------------------------------------
@pytest.mark.parametrize("index", ["[]", '{"timesteps": "many"}', '{"timesteps": 5, "state": "../../x.pt"}', "{",
                                   '{"timesteps": 480}'])
def test_a_corrupt_checkpoint_index_is_a_one_line_error(run, capsys, index):
    (run / "checkpoints" / "checkpoint.json").write_text(index)
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm train: error:") and "checkpoint" in err and "Traceback" not in err
