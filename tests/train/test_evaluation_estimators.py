"""evaluate_controller's estimators: the Rao-Blackwellised HVU survival beside the Bernoulli one, the
HVU-blind view that keeps it exact for reactive controllers, layout-level intervals."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from swarm_env import load_scenario
from train.evaluation import evaluate_controller, summary

QUICK = dict(n_attackers=6, n_defenders=2, t_final=2.0, dt=0.1, attacker_distance=1.5, attacker_spread=2.0,
             lambda_a=0.1, defender_radius=3.0)


class Pursue:
    """Accelerate toward the attackers' centroid; with ``react``, stop once the HVU is dead."""

    def __init__(self, react: bool) -> None:
        self.react = react

    def __call__(self, state):
        c = state.attacker_pos.mean(1, keepdim=True)
        u = torch.nn.functional.normalize(c - state.defender_pos, dim=-1)
        if self.react:
            u = u * state.hvu_alive[:, None, None].to(u.dtype)
        return u


def test_rb_reported_beside_bernoulli_and_summary_is_json_ready():
    sc = load_scenario("small_20v5", **QUICK)
    res = evaluate_controller(None, sc, runs=400, seed=1, layout_seed=0)
    s = summary(res, curves=False)
    assert "per_run" not in s and s["hvu_blind"] is True
    est = s["hvu_estimators"]
    assert est["bernoulli"]["mean"] == s["hvu_survival"]["mean"]
    assert est["rao_blackwell"] == s["hvu_survival_rb"]
    assert est["variance"]["rao_blackwell"] < est["variance"]["bernoulli"]
    assert res["per_run"]["hvu_rb"].shape == (400,)


def test_hvu_blind_leaves_every_hvu_outcome_and_makes_rb_that_of_the_unreactive_path():
    sc = load_scenario("small_20v5", **QUICK)
    kw = dict(runs=300, seed=2, layout_seed=0)
    blind = evaluate_controller(Pursue(react=True), sc, **kw)
    seeing = evaluate_controller(Pursue(react=True), sc, hvu_blind=False, **kw)
    never = evaluate_controller(Pursue(react=False), sc, **kw)
    # the HVU's outcome of every run is the same whether the controller sees its death or not
    np.testing.assert_array_equal(blind["per_run"]["hvu_alive"], seeing["per_run"]["hvu_alive"])
    np.testing.assert_array_equal(blind["per_run"]["hvu_alive"], never["per_run"]["hvu_alive"])
    # blind, the path is the unreactive one: its conditional survivals are exact
    np.testing.assert_allclose(blind["per_run"]["hvu_rb"], never["per_run"]["hvu_rb"], rtol=0, atol=0)
    # seeing the death changes the path after it, hence the conditional survival of the dead runs
    dead = seeing["per_run"]["hvu_alive"] == 0
    assert dead.any()
    assert not np.allclose(seeing["per_run"]["hvu_rb"][dead], never["per_run"]["hvu_rb"][dead])


def test_layout_level_intervals_with_attacker_layouts():
    sc = load_scenario("small_20v5", **QUICK)
    res = evaluate_controller(None, sc, runs=40, seed=0, layout_seed=0, attacker_layouts=[1_000_000, 1_000_001, 1_000_002])
    est = res["hvu_estimators"]
    assert est["rao_blackwell_layouts"]["clusters"] == 3
    assert len(res["hvu_survival_rb_by_layout"]) == 3
    assert est["rao_blackwell_layouts"]["mean"] == pytest.approx(np.mean(res["hvu_survival_rb_by_layout"]))


def test_compare_rows_gain_the_paired_difference_to_the_best_row():
    from train.compare import add_paired_differences

    rows = [{"label": "a"}, {"label": "b"}, {"label": "det"}]
    a = np.linspace(0.2, 0.8, 40)
    add_paired_differences(rows, [a, a - 0.05, None], runs_per_layout=10)
    assert rows[0]["best"] == rows[1]["best"] == "a" and "paired_difference_to_best" not in rows[2]
    d = rows[1]["paired_difference_to_best"]
    assert d["mean"] == pytest.approx(-0.05) and d["clusters"] == 4 and d["hi"] < 0
