"""CLI smoke tests: swarm optimize (and --resume), swarm evaluate, swarm reproduce --quick."""

from __future__ import annotations

import json

from train.cli import main

SET = ["--set", "t_final=5", "--set", "attacker_distance=12"]


def test_optimize_resume_and_evaluate(tmp_path, capsys) -> None:
    out = tmp_path / "opt"
    argv = ["optimize", "--scenario", "small_20v5", "--mode", "P2", "--order", "6", "--iters", "2",
            "--stationary-iters", "1", "--out", str(out), "--no-progress", *SET]
    assert main(argv) == 0
    for f in ("trajectory.npz", "results.json", "trajectories.png", "survival.png", "objective.png",
              "checkpoint.pt", "config.yaml"):
        assert (out / f).exists(), f
    res = json.loads((out / "results.json").read_text())
    assert res["max_abs_accel_control_point"] <= res["u_max"] and 0 <= res["one_minus_q0"] <= 1
    assert main([*argv, "--resume"]) == 0
    res2 = json.loads((out / "results.json").read_text())
    assert res2["objective"] == res["objective"]

    ev = tmp_path / "ev"
    assert main(["evaluate", "--controller", str(out / "trajectory.npz"), "--mode", "P0", "--runs", "8",
                 "--out", str(ev)]) == 0
    e = json.loads((ev / "evaluation.json").read_text())
    assert e["runs"] == 8 and e["layout_seed"] == 0 and e["scenario"] == "small_20v5"
    assert (ev / "survival.png").exists() and (ev / "trajectories.png").exists()
    assert main(["evaluate", "--controller", "stationary", "--scenario", "small_20v5", "--mode", "P3", *SET]) == 0
    assert "HVU survival" in capsys.readouterr().out
    assert main(["evaluate", "--controller", "nonsense", "--scenario", "small_20v5"]) == 2


def test_reproduce_quick(tmp_path) -> None:
    out = tmp_path / "docs"
    assert main(["reproduce", "--quick", "--out", str(out), "--no-progress"]) == 0
    text = (out / "findings.md").read_text()
    assert "(a)" in text and "(b)" in text and "P1" in text
    for f in ("a_trajectories.png", "a_survival.png", "b_models.png", "b_trajectories.png", "b_strength.png",
              "reproduce.json"):
        assert (out / f).exists(), f
    assert "Plan strength" in text and "| 1.00 |" in text and "Objective J by iteration" in text
