"""One-line ``swarm X: error: ...`` messages instead of tracebacks (issue 14, item 9)."""

from __future__ import annotations

import errno
import os

import numpy as np
import pytest

from train.cli import main


@pytest.fixture
def files(tmp_path):
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "garbage.npz").write_bytes(b"\x80\x04garbage, perhaps a pickle")
    np.savez(tmp_path / "no_t_final.npz", control_points=np.zeros((5, 3, 3)))
    np.savez(tmp_path / "ok.npz", control_points=np.zeros((5, 3, 3)), t_final=np.array(5.0))
    data = (tmp_path / "ok.npz").read_bytes()
    (tmp_path / "truncated.npz").write_bytes(data[: len(data) // 2])
    (tmp_path / "adir").mkdir()
    return tmp_path


@pytest.mark.parametrize(("argv", "needle"), [
    (["evaluate", "--controller", "{d}/empty.npz", "--scenario", "small_20v5"], "empty file"),
    (["evaluate", "--controller", "{d}/truncated.npz", "--scenario", "small_20v5"], "truncated"),
    (["evaluate", "--controller", "{d}/garbage.npz", "--scenario", "small_20v5"], "not a Bernstein trajectory"),
    (["evaluate", "--controller", "{d}/no_t_final.npz", "--scenario", "small_20v5"], "t_final"),
    (["evaluate", "--controller", "stationary", "--scenario", "{d}/adir"], "is a directory"),
    (["simulate", "--scenario", "{d}/adir", "--runs", "1"], "is a directory"),
    (["train", "--config", "{d}/adir"], "is a directory"),
    (["train", "--config", "ppo_shared_small", "--set", "k=[1,"], "not valid YAML"),
    (["evaluate", "--controller", "stationary", "--scenario", "small_20v5", "--set", "t_final=[1,"], "not valid YAML"),
])
def test_user_errors_are_one_line(files, capsys, argv, needle):
    assert main([a.format(d=files) for a in argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"swarm {argv[0]}: error:") and needle in err, err
    assert "\n" not in err and "Traceback" not in err and "allow_pickle" not in err


@pytest.mark.parametrize("option", ["--threads", "--runs"])
def test_evaluate_rejects_non_positive_counts_at_parse_time(capsys, option):
    with pytest.raises(SystemExit) as exc:
        main(["evaluate", "--controller", "stationary", option, "-1"])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and f"argument {option}: expected a whole number" in err and "got -1" in err, err


def test_a_full_disk_is_a_one_line_error_and_leaves_no_partial_file(tmp_path, capsys, monkeypatch):
    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    out = tmp_path / "out"
    assert main(["evaluate", "--controller", "stationary", "--scenario", "small_20v5", "--runs", "2",
                 "--set", "t_final=2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("swarm evaluate: error:") and "no space left on device" in err and "\n" not in err
    assert not [p for p in out.rglob("*") if p.is_file()]  # nothing half-written
