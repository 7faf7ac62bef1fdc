"""The estimators of swarm_env.sim.stats: the Rao-Blackwellised HVU survival, paired differences,
layout-level intervals."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from swarm_env import Simulator, load_scenario
from swarm_env.sim.stats import (
    cluster_interval,
    estimator_summary,
    paired_difference,
    rao_blackwell_survival,
    t_quantile,
)

# a close fight that ends quickly: the HVU survives about half the time
QUICK = dict(n_attackers=6, n_defenders=2, t_final=2.0, dt=0.1, attacker_distance=1.5, attacker_spread=2.0, lambda_a=0.1,
             defender_radius=3.0, mode="P0")


def _runs(n: int, seed: int = 3):
    sim = Simulator(load_scenario("small_20v5", **QUICK), batch_size=n, seed=seed)
    with torch.no_grad():
        h = sim.rollout(reset=True)
    return h.hvu_q[-1].double().numpy(), rao_blackwell_survival(h.hvu_log_q[-1]), h


def test_rao_blackwell_agrees_with_bernoulli_on_1e4_runs_and_is_tighter():
    alive, rb, _ = _runs(10_000)
    est = estimator_summary(alive, rb)
    b, r = est["bernoulli"]["mean"], est["rao_blackwell"]["mean"]
    assert 0.1 < b < 0.9  # the scenario is not saturated: the test can tell
    # within Monte Carlo error: 4 standard errors of the difference of the paired estimates
    se = float(np.std(alive - rb, ddof=1)) / math.sqrt(alive.size)
    assert abs(b - r) < 4 * se
    assert est["variance"]["rao_blackwell"] < est["variance"]["bernoulli"]
    assert 0 < est["width_ratio"] < 1
    assert est["rao_blackwell"]["lo"] <= r <= est["rao_blackwell"]["hi"]


def test_hvu_log_q_in_p0_accumulates_the_factors_past_the_hvu_death():
    alive, rb, h = _runs(256)
    dead = alive == 0
    assert dead.any()
    assert np.all(rb[dead] > 0)  # the conditional survival is a probability, not the flag
    assert np.all(np.diff(h.hvu_log_q.double().numpy(), axis=0) <= 1e-12)  # factors <= 1
    assert np.all((rb >= 0) & (rb <= 1))


def test_paired_difference_is_tighter_than_unpaired_and_cluster_interval_is_wider():
    rng = np.random.default_rng(0)
    layout = np.repeat(np.arange(10), 50)
    effect = rng.normal(0, 0.2, 10)[layout]  # layout effect shared by both controllers
    a = np.clip(0.5 + effect + rng.normal(0, 0.05, 500), 0, 1)
    b = np.clip(a - 0.03 + rng.normal(0, 0.01, 500), 0, 1)
    runs = paired_difference(a, b)
    assert runs["lo"] > 0 and runs["n"] == 500
    unpaired_half = 1.96 * math.sqrt(a.var(ddof=1) / 500 + b.var(ddof=1) / 500)
    assert runs["hi"] - runs["mean"] < unpaired_half / 3
    lay = paired_difference(a, b, clusters=layout)
    assert lay["clusters"] == 10 and lay["mean"] == pytest.approx(runs["mean"])
    c = cluster_interval(a, layout)
    assert c["hi"] - c["lo"] > 2 * 1.96 * a.std(ddof=1) / math.sqrt(500)  # layouts, not runs, are the units
    with pytest.raises(ValueError, match="paired"):
        paired_difference(a, b[:-1])


def test_t_quantile_and_degenerate_cases():
    assert t_quantile(1) == pytest.approx(12.706, abs=1e-3)
    assert t_quantile(5000) == pytest.approx(1.96, abs=1e-3)
    one = cluster_interval([0.3, 0.5], [7, 7])
    assert one["clusters"] == 1 and one["lo"] == one["hi"] == pytest.approx(0.4)
    est = estimator_summary([1.0, 1.0], [0.9, 0.95])
    assert est["width_ratio"] is None  # the Bernoulli samples have no spread
