"""Monte Carlo evaluation: reproducible, paired, controller-agnostic; controller resolution."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.base import StationaryController
from agents.bernstein import BernsteinTrajectory
from agents.registry import register_name, resolve_controller
from agents.trajectory import TrajectoryController
from swarm_env import initial_layout, load_scenario
from train.evaluation import evaluate_controller, summary

SC = dict(t_final=10.0, attacker_distance=14.0)


def _sc():
    return load_scenario("small_20v5", **SC)


def test_p0_evaluation_with_a_fixed_seed_is_reproducible() -> None:
    a = evaluate_controller(StationaryController(), _sc(), "P0", runs=24, seed=5, layout_seed=2)
    b = evaluate_controller(StationaryController(), _sc(), "P0", runs=24, seed=5, layout_seed=2)
    c = evaluate_controller(StationaryController(), _sc(), "P0", runs=24, seed=6, layout_seed=2)
    for k in ("hvu_survival", "attackers_destroyed", "defenders_lost"):
        assert a[k] == b[k]
    assert np.array_equal(a["curves"].attackers, b["curves"].attackers)
    assert not np.array_equal(a["curves"].attackers, c["curves"].attackers)  # other draws
    lo, hi = a["hvu_survival"]["lo"], a["hvu_survival"]["hi"]
    assert 0 <= lo <= a["hvu_survival"]["mean"] <= hi <= 1
    assert a["runs"] == 24 and a["curves"].t.shape == (201,)


def test_trajectory_and_stationary_agree_when_the_trajectory_stays_put() -> None:
    """Paired: same layout, same draws; a stationary trajectory is the stationary controller."""
    sc = _sc()
    _, dfd = initial_layout(sc, 2, dtype=torch.float64)
    tr = BernsteinTrajectory.stationary(dfd, 6, sc.t_final)
    for mode in ("P0", "P2"):
        a = evaluate_controller(StationaryController(), sc, mode, runs=16, seed=3, layout_seed=2)
        b = evaluate_controller(TrajectoryController(tr), sc, mode, runs=16, seed=3, layout_seed=2)
        assert np.allclose(a["curves"].hvu, b["curves"].hvu, atol=1e-5)
        assert np.allclose(a["curves"].attackers, b["curves"].attackers, atol=1e-5)


def test_deterministic_modes_report_model_probabilities() -> None:
    r = evaluate_controller(None, _sc(), "P2", runs=50, seed=0, layout_seed=0)
    assert r["runs"] == 1
    q0 = r["hvu_survival"]["mean"]
    assert r["hvu_survival"]["lo"] == q0 == r["hvu_survival"]["hi"]
    assert np.isclose(1 - q0, r["hvu_one_minus_q0"], atol=1e-6)
    s = summary(r)
    assert isinstance(s["curves"]["hvu"], list) and "positions" not in s
    # one layout per run when no layout seed is given
    r = evaluate_controller(None, _sc(), "P1", runs=3, seed=0, layout_seed=None)
    assert r["runs"] == 3


def test_trajectory_from_another_layout_is_refused() -> None:
    sc = _sc()
    _, dfd = initial_layout(sc, 2, dtype=torch.float64)
    tr = BernsteinTrajectory.stationary(dfd, 6, sc.t_final)
    with pytest.raises(ValueError, match="layout"):
        evaluate_controller(TrajectoryController(tr), sc, "P0", runs=4, seed=0, layout_seed=3)


def test_resolve_controller(tmp_path) -> None:
    assert isinstance(resolve_controller("stationary", _sc()), StationaryController)
    tr = BernsteinTrajectory.stationary(torch.zeros(5, 3), 6, 10.0)
    tr.save(tmp_path / "trajectory.npz")
    for spec in (tmp_path / "trajectory.npz", str(tmp_path)):
        c = resolve_controller(spec, _sc())
        assert isinstance(c, TrajectoryController) and c.open_loop
    with pytest.raises(ValueError, match="unknown controller"):
        resolve_controller("no-such-controller", _sc())
    with pytest.raises(FileNotFoundError):
        resolve_controller(str(tmp_path / "missing.npz"), _sc())
    register_name("test-zero", lambda scenario: StationaryController())
    assert isinstance(resolve_controller("test-zero"), StationaryController)
