"""``swarm optimize --task SUITE:TASK --draw K`` and ``swarm reproduce --plans ... --task``: plans for
a benchmark task's held-out draw, built from the draw the benchmark evaluates, flown on it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from agents.bernstein import BernsteinTrajectory
from swarm_env.sim.tasks import Task
from train.cli import main

# a tiny task: small_20v5's weapons, a close swarm of 6 to 8 attackers, a 5 s engagement
SUITE = """name: tiny_suite
tasks:
  - name: tiny
    scenario: small_20v5
    attackers: [6, 8]
    defenders: 3
    azimuth: [-30, 30]
    distance: [10, 12]
    spread: [3, 4]
    params: {sigma_a: [1.8, 2.2]}
    overrides: {t_final: 5.0, dt: 0.1}
controllers:
  - {label: stationary, spec: stationary}
"""
FAST = ["--order", "4", "--iters", "2", "--stationary-iters", "1", "--threads", "1", "--no-progress"]


@pytest.fixture
def suite(tmp_path):
    path = tmp_path / "tiny_suite.yaml"
    path.write_text(SUITE)
    return path


def _draw(k: int):
    import yaml

    data = yaml.safe_load(SUITE)
    return Task(data["tasks"][0], suite=data["name"]).heldout_draws(1, k)[0]


def test_p0_selection_and_objective_fly_the_draws_own_state(suite, tmp_path) -> None:
    from agents.optimizer import OptimizeConfig, build_objective
    from agents.optimizer.p0 import P0Validator
    from train.commands.optimize import resolve_task

    task, draw = resolve_task(f"{suite}:tiny", 2)
    obj = build_objective(OptimizeConfig(mode="P0", order=4, task=task, draw=2, p0_runs=4))
    att, dfd = draw.layout(torch.float32)
    start = obj._batch.start
    assert start.attacker_pos.shape[0] == 4
    assert torch.allclose(start.attacker_pos, att.expand(4, -1, -1), atol=1e-6)
    assert torch.allclose(start.defender_pos[0], dfd, atol=1e-6)
    assert np.allclose(obj.fixed[:, 0], draw.layout(torch.float64)[1].numpy())  # C_0: the draw's defenders
    meta = obj.trajectory(obj.stationary_free()).meta
    assert (meta["task"], meta["draw"], meta["draw_label"], meta["mode"]) == ("tiny_suite:tiny", 2, draw.label, "P0")
    v = P0Validator(obj.base, 6)(obj.base.stationary_free())
    assert v["runs"] == 6 and 0.0 <= v["survival_rb"] <= 1.0
    with pytest.raises(ValueError, match="layouts=1 and no scenario overrides"):
        OptimizeConfig(task=task, layouts=2)


@pytest.mark.slow
def test_cli_plans_a_task_draw_as_the_benchmark_does_and_reproduce_flies_it_only_there(suite, tmp_path, capsys) -> None:
    from train.benchmark import build_open_loop_plan
    from train.findings import fly_p0

    a, b = tmp_path / "a", tmp_path / "b"
    for out, k in ((a, 0), (b, 1)):
        assert main(["optimize", "--task", f"{suite}:tiny", "--draw", str(k), "--mode", "P2", "--starts", "heuristic",
                     "--p0-select-every", "0", "--out", str(out), *FAST]) == 0
    draw = _draw(1)
    assert draw.heldout and draw.label != _draw(0).label
    plan = BernsteinTrajectory.load(b / "trajectory.npz")
    assert plan.meta["task"] == "tiny_suite:tiny" and plan.meta["draw"] == 1 and plan.meta["draw_label"] == draw.label
    _, dfd = draw.layout(torch.float64)
    assert np.allclose(plan.initial_position.numpy(), dfd.numpy(), atol=1e-6)
    res = json.loads((b / "results.json").read_text())
    assert res["task_draw"]["label"] == draw.label and res["task_draw"]["heldout"]
    # the benchmark's per-draw plan of this draw (same guess, same loop, same budget) is this plan
    ctrl, _ = build_open_loop_plan(draw, 1, {"mode": "P2", "order": 4, "iters": 2}, torch.float32)
    sc = draw.scenario
    mine = plan.on_grid(sc.dt, sc.n_steps).double().numpy()
    theirs = ctrl._grid[:, 0].double().numpy()  # (T + 1, M, 3): the per-draw plan on the step grid
    assert mine.shape == theirs.shape and np.abs(mine - theirs).max() < 1e-4

    rep = tmp_path / "rep"
    assert main(["reproduce", "--plans", f"x={a / 'trajectory.npz'}", "--task", f"{suite}:tiny", "--draw", "0",
                 "--runs", "30", "--seed", "3", "--threads", "1", "--out", str(rep)]) == 0
    got = json.loads((rep / "p0_plans.json").read_text())
    d0 = _draw(0)
    assert got["task_draw"]["label"] == d0.label
    alive = fly_p0(BernsteinTrajectory.load(a / "trajectory.npz"), d0.scenario, 30, 3,
                   positions=d0.layout(torch.float32))
    assert got["sets"]["layout"]["plans"]["x"]["survival"] == pytest.approx(alive.mean())
    assert "Task draw " + d0.label in (rep / "p0_plans.md").read_text()
    capsys.readouterr()
    assert main(["reproduce", "--plans", f"x={b / 'trajectory.npz'}", "--task", f"{suite}:tiny", "--draw", "0",
                 "--runs", "30", "--out", str(rep)]) == 2
    assert "made for task 'tiny_suite:tiny' draw 1" in capsys.readouterr().err


@pytest.mark.parametrize("argv, message", [
    (["--task", "no_colon"], "give SUITE:TASK"),
    (["--task", "SUITE:nope"], "'nope' is not a task of suite"),
    (["--task", "SUITE:tiny", "--scenario", "small_20v5"], "drop --scenario"),
    (["--task", "SUITE:tiny", "--layout-seed", "3"], "drop --scenario, --set, --layout-seed"),
])
def test_bad_task_options_fail_with_one_line(suite, tmp_path, capsys, argv, message) -> None:
    argv = [a.replace("SUITE", str(suite)) for a in argv]
    assert main(["optimize", *argv, "--out", str(tmp_path / "o"), *FAST]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
