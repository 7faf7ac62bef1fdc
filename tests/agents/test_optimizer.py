"""Objective gradient against finite differences, and the optimiser making progress."""

from __future__ import annotations

import numpy as np
import pytest

from agents.bernstein import BernsteinTrajectory
from agents.optimizer import OptimizeConfig, TrajectoryObjective, heuristic_guesses, optimize_trajectories
from swarm_env import load_scenario

# attackers start 14 from the HVU so the fight starts within a short horizon
SMALL = dict(t_final=6.0, attacker_distance=14.0)


@pytest.mark.parametrize("mode", ["P1", "P2", "P3"])
def test_autograd_gradient_matches_finite_differences(mode: str) -> None:
    sc = load_scenario("small_20v5", **SMALL)
    obj = TrajectoryObjective(sc, mode, layout_seed=1, order=8, dtype="float64", w_attackers=0.1, w_defenders=0.2)
    guesses = dict(heuristic_guesses(obj.scenario, obj.defender_pos.numpy(), 8))
    x = guesses["shell r=3 arrive=4"][:, 2:] + np.random.default_rng(0).normal(size=obj.free_shape) * 0.3
    _, g, _ = obj.value_and_grad(x)
    assert np.abs(g).max() > 1e-6  # the defenders are in the fight: a real test
    rng = np.random.default_rng(1)
    eps = 1e-5
    for _ in range(3):
        d = rng.normal(size=x.shape)
        d /= np.linalg.norm(d)
        fd = (obj.value(x + eps * d)[0] - obj.value(x - eps * d)[0]) / (2 * eps)
        assert np.isclose(float((g * d).sum()), fd, rtol=2e-4, atol=1e-8), (float((g * d).sum()), fd)
    # and single coordinates with the largest partial derivatives
    for idx in np.argsort(-np.abs(g).ravel())[:3]:
        e = np.zeros(x.size)
        e[idx] = 1.0
        e = e.reshape(x.shape)
        fd = (obj.value(x + eps * e)[0] - obj.value(x - eps * e)[0]) / (2 * eps)
        assert np.isclose(g.ravel()[idx], fd, rtol=2e-4, atol=1e-8)


def test_optimiser_lowers_objective_from_stationary_start_on_small_20v5() -> None:
    cfg = OptimizeConfig(scenario="small_20v5", mode="P2", order=10, starts=("stationary",), stationary_iters=4,
                         lr=0.5, overrides=dict(t_final=20.0, attacker_distance=20.0))
    res = optimize_trajectories(cfg, progress=False)
    hist = [h["objective"] for h in res.history]
    initial = res.starts[0]["initial"]["objective"]
    assert res.info["objective"] < initial - 1e-3, (initial, hist, res.info)
    assert res.trajectory.max_abs_accel_cp() <= load_scenario("small_20v5").defender_max_accel
    assert np.allclose(res.trajectory.initial_position.numpy(), res.objective.defender_pos.numpy())


def test_optimiser_keeps_the_best_start_and_resumes(tmp_path) -> None:
    base = dict(scenario="small_20v5", mode="P2", order=6, overrides=dict(t_final=5.0, attacker_distance=12.0),
                checkpoint_every=1)
    r1 = optimize_trajectories(OptimizeConfig(**base, iters=2, stationary_iters=1), checkpoint=tmp_path / "c.pt",
                               progress=False)
    assert [s["start"] for s in r1.starts] == ["heuristic", "stationary"]
    assert r1.info["objective"] <= min(s["best"]["objective"] for s in r1.starts) + 1e-12
    # resuming a finished run does no more work and returns the same best
    r2 = optimize_trajectories(OptimizeConfig(**base, iters=2, stationary_iters=1), checkpoint=tmp_path / "c.pt",
                               resume=True, progress=False)
    assert r2.info["objective"] == r1.info["objective"] and len(r2.history) == len(r1.history)
    assert isinstance(r2.trajectory, BernsteinTrajectory)


def test_objective_rejects_p0() -> None:
    with pytest.raises(ValueError, match="P1, P2 or P3"):
        TrajectoryObjective("small_20v5", "P0")
