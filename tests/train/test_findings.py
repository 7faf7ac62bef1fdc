"""The plan-strength sweep of finding (b) (train.findings)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.bernstein import BernsteinTrajectory
from agents.optimizer import heuristic_guesses
from swarm_env import initial_layout, load_scenario
from train.findings import plan_strength_markdown, plan_strength_sweep, plot_plan_strength


def test_blends_span_stationary_to_the_plan_and_stay_feasible(tmp_path) -> None:
    sc = load_scenario("small_20v5", t_final=12.0, attacker_distance=16.0)
    _, dfd = initial_layout(sc, 0, dtype=torch.float64)
    c = dict(heuristic_guesses(sc, dfd.numpy(), 8))["shell r=3 arrive=4"]
    plan = BernsteinTrajectory(torch.as_tensor(c), sc.t_final)
    rows = plan_strength_sweep(plan, sc, [0.0, 0.5, 1.0], runs=8)
    assert [r["alpha"] for r in rows] == [0.0, 0.5, 1.0]
    # a = 0 is the stationary plan: no acceleration at all; a = 1 the plan itself; every blend within the bound
    assert rows[0]["max_abs_accel_control_point"] < 1e-12
    assert np.isclose(rows[2]["max_abs_accel_control_point"], plan.max_abs_accel_cp())
    assert all(r["max_abs_accel_control_point"] <= sc.defender_max_accel for r in rows)
    for r in rows:
        for m in ("P0", "P1", "P2", "P3"):
            h = r[m]["hvu_survival"]
            assert 0.0 <= h["lo"] <= h["mean"] <= h["hi"] <= 1.0
    assert rows[0]["P1"]["attackers_destroyed"] < rows[2]["P1"]["attackers_destroyed"]  # the plan fights, stationary not
    md = plan_strength_markdown(rows, 8)
    assert md.count("\n| ") == 4  # header + 3 rows
    plot_plan_strength(rows, tmp_path / "s.png", "t")
    assert (tmp_path / "s.png").stat().st_size > 10_000


def test_paired_summary_pairs_the_draws_and_clusters_by_layout() -> None:
    from train.findings import paired_markdown, paired_summary

    rng = np.random.default_rng(0)
    a = rng.random(400) < 0.8
    b = a.copy()
    b[:40] = False  # b loses exactly the first 40 draws a won or lost: a paired difference
    s = paired_summary({"a": a, "b": b})
    d = s["differences"]["a - b"]
    assert d["mean"] == pytest.approx(float(a[:40].sum()) / 400)
    assert d["lo"] > 0  # paired: a difference this consistent is significant
    assert s["plans"]["a"]["lo"] < s["plans"]["a"]["survival"] < s["plans"]["a"]["hi"]
    c = paired_summary({"a": a, "b": b}, clusters=20)  # 20 layouts x 20 draws
    assert c["differences"]["a - b"]["mean"] == pytest.approx(d["mean"]) and c["differences"]["a - b"]["se"] != d["se"]
    assert "| a - b |" in paired_markdown(s, ["a"])


def test_best_plan_table_differences_to_the_best_plan_with_the_runs_compute(tmp_path) -> None:
    import json

    from train.findings import best_plan_markdown, paired_summary, plan_compute

    rng = np.random.default_rng(1)
    a = rng.random(300) < 0.5
    b = a | (rng.random(300) < 0.5)  # b survives wherever a does, and more: the best plan
    s = paired_summary({"a": a, "b": b})
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.json").write_text(json.dumps(dict(mode="P0", wall_s=12.5, n_rollouts=5,
                                                      starts=[dict(iterations=3), dict(iterations=1)])))
    (run / "config.yaml").write_text("optimize:\n  p0_runs: 16\n  init: x.npz\n")
    (run / "p0_selection.json").write_text(json.dumps(dict(rows=[dict(p0_runs=10), dict(p0_runs=40)])))
    c = plan_compute(run / "trajectory.npz")
    assert c == dict(wall_s=12.5, iterations=4, rollouts=80, validation_runs=50, mode="P0", init="x.npz")
    assert plan_compute(tmp_path / "elsewhere" / "t.npz") is None
    md = best_plan_markdown(s, {"a": None, "b": c}).splitlines()
    assert "minus the best (b)" in md[0]
    assert md[2].startswith("| b |") and "0 (best)" in md[2] and "| 12 | 4 | 80 | 50 |" in md[2]
    d = s["differences"]["a - b"]  # row minus column: a - b, the table's "a minus the best"
    assert d["hi"] < 0 and md[3].startswith("| a |") and f"{d['mean']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}]" in md[3]
    assert md[3].endswith("| ? | ? | ? | ? |")
