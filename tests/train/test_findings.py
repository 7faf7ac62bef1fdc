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
