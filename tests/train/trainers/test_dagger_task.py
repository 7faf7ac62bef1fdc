"""DAgger on a task's training draws (``dagger.task``), the residual on each draw's own plan
(``policy.residual: draw_plan``), and the benchmark row that trains it (``train:``)."""

from __future__ import annotations

import json

import pytest
import torch

from agents.feedback import APGController
from swarm_env.sim.rng import is_heldout_layout
from train.benchmark import load_suite, run_benchmark, train_folder
from train.config import ConfigError, load_train_config
from train.trainers.dagger import TaskDraws

# the quick suite's tiny task (2 s, 2 defenders, 5-7 attackers): seconds per round
BASE = {
    "name": "dagger_task_tiny", "scenario": "small_20v5", "algo": "dagger",
    "dagger": {"task": "quick:tiny", "teacher": "mpc:draw_plan?replan_every=1&iters=1", "rounds": 1, "runs": 4,
               "layouts": 2, "layout_pool": 3, "teacher_rounds": 1, "epochs": 2, "eval_draws": 2},
    "policy": {"residual": "draw_plan", "draw_plan": {"mode": "P2", "iters": 1, "order": 3}, "plan_lookahead": 0.5,
               "net_arch": [16]},
    "eval": {"freq": 1, "episodes": 4, "mode": "P0"}, "select": {"layouts": 2, "runs": 2},
    "checkpoint": {"freq": 1, "keep": 1}, "torch_threads": 1,
}


def _cfg(**sections):
    data = json.loads(json.dumps(BASE))
    for k, v in sections.items():
        data[k] = {**data[k], **v} if isinstance(v, dict) and isinstance(data.get(k), dict) else v
    return load_train_config(data)


@pytest.mark.parametrize("change, match", [
    ({"dagger": {"task": None, "teacher": "greedy"}}, "needs the draws of a task"),
    ({"dagger": {"task": None}}, "set dagger.task too"),
    ({"policy": {"residual": "plan:runs/opt_small", "draw_plan": None}}, "one layout's plan"),
    ({"policy": {"draw_plan": None}}, "go together"),
    ({"env": {"layout_seed": 0}}, "give every engagement's positions"),
    ({"dagger": {"task": "quick"}}, "SUITE:TASK"),
])
def test_task_training_configs_that_cannot_work_are_refused(change, match):
    with pytest.raises(ConfigError, match=match):
        _cfg(**change)


def test_a_residual_on_the_draws_plan_refuses_to_run_without_that_plan():
    from swarm_env import Simulator, load_scenario

    ctrl = APGController.from_config(_cfg())
    sim = Simulator(load_scenario("small_20v5", t_final=2.0, dt=0.1), batch_size=1, seed=0)
    sim.reset()
    with pytest.raises(ValueError, match="set_base"):
        ctrl.reset(sim)
    with pytest.raises(ValueError, match="only a residual on the draw's plan"):
        APGController.from_config(_cfg(policy={"residual": "greedy", "draw_plan": None, "plan_lookahead": None}),
                                  ).set_base(object())


def test_training_draws_are_training_draws_and_validation_is_disjoint():
    draws = TaskDraws("quick:tiny", _cfg(dagger={"layout_pool": 5}))
    val = draws.validation(4)
    pool = {d.label for d in draws.pool}
    assert len(pool) == 5 and not any(d.heldout or is_heldout_layout(d.param_seed) for d in draws.pool + val)
    assert pool.isdisjoint(d.label for d in val)
    assert [d.label for d in draws.round_draws(2, 2)] == [draws.pool[4].label, draws.pool[0].label]  # cycled
    with pytest.raises(ValueError, match="not a task of suite"):
        TaskDraws("quick:nope", _cfg())
    with pytest.raises(ValueError, match="set scenario: paper_50v50"):
        TaskDraws("paper_calibrated:paper_50v50", _cfg())


def test_the_untrained_student_is_its_draws_plan_tracker():
    cfg = _cfg()
    draws = TaskDraws(cfg.dagger.task, cfg)
    d = draws.validation(1)[0]
    ctrl = APGController.from_config(cfg)
    out_student = draws.evaluate(ctrl, [d], runs=4, seed=3)
    out_plan = draws.evaluate(_Tracker(draws, d), [d], runs=4, seed=3)
    assert out_student["hvu_survival"] == out_plan["hvu_survival"]  # zero-initialised output layer: the base exactly
    assert 0 <= out_student["hvu_survival"]["mean"] <= 1 and out_student["draws"] == [d.label]


class _Tracker:
    """The draw's plan tracker as a controller (``prepare`` gives nothing to a non-student)."""

    open_loop = False
    residual = None

    def __init__(self, draws, d):
        self.t = draws.tracker(d)

    def reset(self, sim):
        self.t.reset(sim)

    def __call__(self, state):
        return self.t(state)


def test_dagger_on_a_task_trains_selects_on_validation_draws_and_the_benchmark_row_uses_it(tmp_path):
    path = tmp_path / "dagger_task_tiny.yaml"
    import yaml

    path.write_text(yaml.safe_dump(BASE))
    suite = load_suite("quick", [f"controllers=[{{label: student, train: {path}}}, "
                                 "{label: 'open-loop Bernstein (P2)', open_loop: {mode: P2, iters: 1, order: 3}}]",
                                 "runs=3", "draws=1"])
    out = tmp_path / "bench"
    res = run_benchmark(suite, out, log=lambda *_: None)
    folder = train_folder(out, "tiny", "student")
    sel = json.loads((folder / "selection.json").read_text())
    assert len(sel["validation"]["draws"]) == 2 and sel["selected_step"] == 1 and "validation draws" in sel["reason"]
    hist = json.loads((folder / "eval_history.json").read_text())
    assert hist[-1]["task"] == "quick:tiny" and len(hist[-1]["draws"]) == 2
    state = torch.load(sorted((folder / "checkpoints").glob("*_state.pt"))[-1], weights_only=True)
    assert state["x"].shape[0] > 0 and torch.isfinite(state["y"]).all()
    rows = {r["label"]: r for r in res["rows"]}
    st = rows["student"]
    assert st["family"] == "learned" and st["build_once_s"] > 0 and st["per_draw_build_s"] > 0
    assert "paired_difference_to_best_open_loop" in st
    cell = next((out / "results" / "tiny" / "student").glob("*.json"))
    stamp = cell.stat().st_mtime_ns
    run_benchmark(suite, out, log=lambda *_: None)  # trained and evaluated: nothing runs again
    assert cell.stat().st_mtime_ns == stamp
    other = load_suite("quick", ["controllers=[{label: student, train: dagger_task_small}]", "draws=1"])
    with pytest.raises(ConfigError, match="not on this suite's task 'quick:tiny'"):
        run_benchmark(other, tmp_path / "b2", log=lambda *_: None)
