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
