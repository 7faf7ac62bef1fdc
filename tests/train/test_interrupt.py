"""Ctrl-C during training (issue 25 item 6): the first SIGINT lets the run finish its iteration (an SB3
rollout and update, an APG iteration, a DAgger round), write a checkpoint and stop with
KeyboardInterrupt; ``--resume`` continues from that checkpoint to the end. ``--resume`` on a folder with
no checkpoint says so."""

from __future__ import annotations

import json
import os
import signal

import pytest

from train.config import load_train_config
from train.runs import StopRequest, latest_checkpoint, make_run_dir
from train.trainers import train

from .trainers.test_dagger import TINY as DAGGER
from .trainers.test_sb3 import TINY as PPO


def test_stop_request_turns_the_first_sigint_into_a_flag_and_the_second_into_an_interrupt(capsys):
    before = signal.getsignal(signal.SIGINT)
    with StopRequest("sweep") as stop:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.requested
        assert "the sweep stops at the next iteration boundary" in capsys.readouterr().err
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
        saved = []
        with pytest.raises(KeyboardInterrupt):
            stop.check(lambda: saved.append(1))
        assert saved == [1]
    assert signal.getsignal(signal.SIGINT) is before


def test_sb3_sigint_checkpoints_at_the_next_rollout_and_resumes_to_the_end(tmp_path, monkeypatch):
    from train.trainers import sb3

    cfg = load_train_config({**PPO, "checkpoint": {"freq": 0}})
    real = sb3._Evaluate.evaluate

    def evaluate(self, final=False):  # Ctrl-C arrives during the evaluation at 160 timesteps (one rollout)
        out = real(self, final)
        if not final and self.model.num_timesteps == 160:
            os.kill(os.getpid(), signal.SIGINT)
        return out

    monkeypatch.setattr(sb3._Evaluate, "evaluate", evaluate)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train(cfg, out, progress=False)
    assert latest_checkpoint(out)["timesteps"] == 160
    assert not (out / "results.json").exists()
    monkeypatch.setattr(sb3._Evaluate, "evaluate", real)
    res = train(cfg, out, resume=True, progress=False)
    assert res["timesteps"] == 480 and res["resumed_from"] == 160


def test_dagger_sigint_checkpoints_after_the_round(tmp_path, monkeypatch):
    from train.trainers import dagger

    cfg = load_train_config({**DAGGER, "checkpoint": {"freq": 0}, "eval": {"freq": 0, "episodes": 8, "mode": "P0"}})
    real = dagger._Dagger.step

    def step(self, it):
        if it == 1:  # Ctrl-C during round 1
            os.kill(os.getpid(), signal.SIGINT)
        return real(self, it)

    monkeypatch.setattr(dagger._Dagger, "step", step)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train(cfg, out, progress=False)
    assert latest_checkpoint(out)["timesteps"] == 2  # round 1 finished, then the checkpoint
    monkeypatch.setattr(dagger._Dagger, "step", real)
    res = train(cfg, out, resume=True, progress=False)
    assert res["iterations"] == 3 and res["resumed_from"] == 2


def test_resume_without_a_checkpoint_says_so(tmp_path, capsys):
    cfg = load_train_config({**PPO, "total_timesteps": 160, "eval": {"freq": 0, "episodes": 4}})
    out = tmp_path / "run"
    make_run_dir(out, {"train": cfg.to_dict()})  # what a session killed before its first checkpoint leaves
    res = train(cfg, out, resume=True, progress=False)
    assert "has no checkpoint (the last session stopped before its first): training starts from the beginning" \
        in capsys.readouterr().err
    assert res["timesteps"] == 160 and json.loads((out / "results.json").read_text())["timesteps"] == 160


@pytest.mark.slow  # two process pools (each worker imports torch): about 30 s quiet, 2 min at load 8
def test_sweep_sigint_lets_the_running_jobs_finish_and_a_rerun_does_the_rest(tmp_path):
    from train.sweep import load_sweep_config, read_results, run_sweep

    cfg = load_sweep_config({
        "name": "ctrl_c", "base": {"kind": "python", "scenario": "small_20v5", "function": "tests.train.test_sweep:fine"},
        "grid": {"arg.x": list(range(6))}, "execution": {"workers": 1}})
    out = tmp_path / "sweep"
    sent = []

    def log(line: str) -> None:  # Ctrl-C as the first job's row is printed
        if "[1/" in line and not sent:
            sent.append(line)
            os.kill(os.getpid(), signal.SIGINT)

    with pytest.raises(KeyboardInterrupt):
        run_sweep(cfg, out, log=log, summary=False)
    done = read_results(out / "results.csv")
    assert 1 <= len(done) < 6 and all(r["status"] == "ok" for r in done)
    res = run_sweep(cfg, out, log=lambda s: None, summary=False)
    assert res["skipped"] == len(done) and res["ran"] == 6 - len(done) and res["ok"] == 6 - len(done)
