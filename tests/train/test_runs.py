"""Run folders never write through a symbolic link to a folder (issue 24 item 7): a symlinked
``checkpoints/`` (or any subfolder a run writes into) is refused before anything is written, and the
keep-N rotation only ever deletes checkpoint files inside the run folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from train.runs import Checkpoints, latest_checkpoint, lock_run_dir, make_run_dir, refuse_symlinked_folders


def _write(path: Path, text: str = "x") -> None:
    path.write_text(text)


def _outside_with_checkpoints(tmp_path: Path) -> tuple[Path, list[Path]]:
    victim = tmp_path / "victim"
    victim.mkdir()
    files = [victim / f"ckpt_{n:012d}_state.pt" for n in (1, 2, 3, 4)]
    for f in files:
        _write(f, "someone else's file")
    return victim, files


def test_symlinked_checkpoints_folder_is_refused_and_nothing_outside_is_touched(tmp_path):
    victim, files = _outside_with_checkpoints(tmp_path)
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoints").symlink_to(victim, target_is_directory=True)
    with pytest.raises(ValueError, match=r"checkpoints: a symbolic link to .*victim.*must be real folders"):
        Checkpoints(run, keep=3)
    with pytest.raises(ValueError, match="symbolic link"):
        latest_checkpoint(run)
    with pytest.raises(ValueError, match="symbolic link"), lock_run_dir(run, "training run"):
        pass
    with pytest.raises(ValueError, match="symbolic link"):
        make_run_dir(run, {"a": 1})
    assert all(f.read_text() == "someone else's file" for f in files)
    assert sorted(p.name for p in victim.iterdir()) == sorted(f.name for f in files)


def test_a_symlinked_folder_deeper_in_the_run_is_refused(tmp_path):
    victim = tmp_path / "victim"
    victim.mkdir()
    (tmp_path / "run" / "jobs" / "abc").mkdir(parents=True)
    (tmp_path / "run" / "jobs" / "abc" / "run").symlink_to(victim, target_is_directory=True)
    with pytest.raises(ValueError, match=r"jobs/abc/run: a symbolic link"):
        refuse_symlinked_folders(tmp_path / "run")


def test_the_run_folder_itself_may_be_a_link(tmp_path):
    real = tmp_path / "disk" / "run"
    real.mkdir(parents=True)
    (tmp_path / "run").symlink_to(real, target_is_directory=True)
    Checkpoints(tmp_path / "run", keep=3).write(1, lambda p: _write(p))
    assert (real / "checkpoints" / "ckpt_000000000001_state.pt").exists()


def test_rotation_keeps_three_and_never_deletes_outside_the_run_folder(tmp_path):
    _victim, files = _outside_with_checkpoints(tmp_path)
    run = tmp_path / "run"
    run.mkdir()  # a checkpoint-named file in the run folder itself is not the series' either
    _write(run / "ckpt_000000000001_state.pt", "in the run folder, not in checkpoints/")
    series = Checkpoints(run, keep=3)
    for n in range(1, 8):
        series.write(n, lambda p: _write(p), lambda p: _write(p))
    names = sorted(p.name for p in (run / "checkpoints").iterdir())
    assert names == ["checkpoint.json", *sorted(f"ckpt_{n:012d}_{k}" for n in (5, 6, 7)
                                                 for k in ("state.pt", "vecnormalize.npz"))]
    assert (run / "ckpt_000000000001_state.pt").exists()
    assert all(f.exists() and f.read_text() == "someone else's file" for f in files)
    assert latest_checkpoint(run)["timesteps"] == 7


def test_resume_of_a_run_with_a_symlinked_checkpoints_folder_is_a_one_line_error(tmp_path, capsys):
    from train.cli import main
    from train.config import load_train_config

    victim, files = _outside_with_checkpoints(tmp_path)
    run = tmp_path / "run"
    make_run_dir(run, {"train": load_train_config("ppo_shared_small").to_dict()})  # what `swarm train` leaves
    (run / "checkpoints").symlink_to(victim, target_is_directory=True)
    assert main(["train", "--resume", str(run), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checkpoints: a symbolic link" in err[0], err
    assert sorted(p.name for p in victim.iterdir()) == sorted(f.name for f in files)
