"""Objective gradient against finite differences, and the optimiser making progress."""

from __future__ import annotations

import numpy as np
import pytest

from agents.bernstein import BernsteinTrajectory
from agents.optimizer import OptimizeConfig, TrajectoryObjective, heuristic_guesses, optimize_trajectories
from swarm_env import load_scenario

# attackers start 14 from the HVU so the fight starts within a short horizon
SMALL = dict(t_final=6.0, attacker_distance=14.0)


def _directional_checks(obj, x, g, eps: float, n: int = 3, seed: int = 1):
    """(autograd, central finite difference) of J along ``n`` random unit directions."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        d = rng.normal(size=x.shape)
        d /= np.linalg.norm(d)
        out.append((float((g * d).sum()), (obj.value(x + eps * d)[0] - obj.value(x - eps * d)[0]) / (2 * eps)))
    return out


@pytest.mark.parametrize("mode", ["P1", "P2", "P3"])
def test_autograd_gradient_matches_finite_differences(mode: str) -> None:
    sc = load_scenario("small_20v5", **SMALL)
    obj = TrajectoryObjective(sc, mode, layout_seed=1, order=8, dtype="float64", w_attackers=0.1, w_defenders=0.2)
    guesses = dict(heuristic_guesses(obj.scenario, obj.defender_pos.numpy(), 8))
    x = guesses["shell r=3 arrive=4"][:, 2:] + np.random.default_rng(0).normal(size=obj.free_shape) * 0.3
    _, g, _ = obj.value_and_grad(x)
    assert np.abs(g).max() > 1e-6  # the defenders are in the fight: a real test
    eps = 1e-5
    for an, fd in _directional_checks(obj, x, g, eps):
        assert np.isclose(an, fd, rtol=2e-4, atol=1e-8), (an, fd)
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


def _far_objective(**kw) -> TrajectoryObjective:
    # 5 s of the default layout: the swarm starts 40 from the HVU and never comes within 25 of a
    # defender or the HVU, far beyond the old kernel cap (erfc argument 25 in float64: r ~ 10)
    sc = load_scenario("small_20v5", t_final=5.0)
    return TrajectoryObjective(sc, "P2", layout_seed=0, order=6, dtype="float64", **kw)


def test_log_hazard_gradient_is_exact_where_every_pair_is_beyond_the_old_cap() -> None:
    from swarm_env.sim.model import Params

    obj = _far_objective()
    x = obj.stationary_free() + np.random.default_rng(0).normal(size=obj.free_shape) * 0.5
    h = obj.rollout(x)
    p = Params.from_scenario(obj.scenario)
    r_def = (h.attacker_pos[:, 0, :, None] - h.defender_pos[:, 0, None]).norm(dim=-1).min()
    r_hvu = h.attacker_pos[:, 0].norm(dim=-1).min()
    assert float(r_def) ** 2 * p.kernel_d > 25 and float(r_hvu) ** 2 * p.kernel_a > 25  # beyond the old cap
    j, g, info = obj.value_and_grad(x)
    assert np.isfinite(j) and info["log10_hazard"] < -100  # 1 - Q0 is 0 to the last bit: only logs see it
    assert np.abs(g).max() > 1.0  # the old objective's gradient here was exactly zero
    for an, fd in _directional_checks(obj, x, g, eps=1e-6):
        assert abs(an - fd) <= 1e-6 * abs(fd), (an, fd)


def test_log_hazard_objective_keeps_improving_a_plan_the_model_calls_safe() -> None:
    # the plan is far from the fight and the HVU "safe" (hazard ~1e-200): the objective still
    # falls, i.e. the optimiser is not stuck at its first iterate as with the capped kernel
    cfg = OptimizeConfig(scenario="small_20v5", mode="P2", order=6, starts=("stationary",), stationary_iters=4,
                         lr=0.5, dtype="float64", overrides=dict(t_final=5.0))
    res = optimize_trajectories(cfg, progress=False)
    trace = [h["objective"] for h in res.history]
    assert trace[-1] < trace[0] - 1.0, trace


def test_hazard_objective_is_available_and_differs() -> None:
    x = None
    vals = {}
    for objective in ("log_hazard", "hazard"):
        obj = _far_objective(objective=objective)
        x = obj.stationary_free() if x is None else x
        vals[objective] = obj.value(x)[0]
    assert vals["log_hazard"] < -100 and 0 <= vals["hazard"] < 1e-100


def test_robust_objective_over_layouts_uses_one_plan_and_the_batch() -> None:
    sc = load_scenario("small_20v5", t_final=8.0, attacker_distance=14.0)
    obj = TrajectoryObjective(sc, "P2", layout_seed=0, order=6, attacker_layouts=[0, 1001, 1002])
    assert obj.batch_size == 3 and obj.free_shape == (5, 5, 3) and obj.n_problems == 1
    x = obj.stationary_free()
    j, g, infos = obj.evaluate(x, grad=True)
    assert j.shape == (1,) and g.shape == x.shape and len(infos) == 1
    singles = [TrajectoryObjective(sc, "P2", layout_seed=0, order=6, attacker_layouts=[s]).value(x)[1]
               for s in (0, 1001, 1002)]
    assert np.isclose(infos[0]["one_minus_q0"], np.mean([s["one_minus_q0"] for s in singles]), rtol=1e-4)


def test_independent_problems_in_one_batch_equal_single_runs() -> None:
    import torch

    from swarm_env import Simulator

    sc = load_scenario("small_20v5", mode="P2", t_final=8.0, attacker_distance=14.0)
    sim = Simulator(sc, 3, seed=0, dtype=torch.float64)
    st = sim.reset()
    sim.step_many(torch.full((3, 5, 3), 0.3, dtype=torch.float64), n=20)  # a state at t = 1 with velocity
    st = sim.state
    obj = TrajectoryObjective.from_state(sc, st, "P2", order=6, dtype=torch.float64)
    x = obj.stationary_free() + np.random.default_rng(3).normal(size=obj.free_shape) * 0.2
    j, g, _ = obj.evaluate(x, grad=True)
    for b in range(3):
        one = TrajectoryObjective.from_state(sc, st.index(b), "P2", order=6, dtype=torch.float64)
        jb, gb, _ = one.evaluate(x[b : b + 1], grad=True)
        assert np.isclose(j[b], jb[0], rtol=1e-10) and np.allclose(g[b], gb[0], rtol=1e-8, atol=1e-12)
    # the plan starts where and as fast as the defenders are: C_0 = s, C_1 = s + w T / n
    grid = obj.grid(torch.as_tensor(x))
    assert torch.allclose(grid[0], st.defender_pos, atol=1e-12)
    assert torch.allclose((grid[1] - grid[0]) / sc.dt, st.defender_vel, atol=0.05)


def test_resume_refuses_a_checkpoint_made_for_another_problem(tmp_path) -> None:
    base = dict(scenario="small_20v5", mode="P2", order=6, overrides=dict(t_final=5.0, attacker_distance=12.0),
                checkpoint_every=1, iters=1, stationary_iters=1)
    optimize_trajectories(OptimizeConfig(**base), checkpoint=tmp_path / "c.pt", progress=False)
    for change, field in ((dict(mode="P1"), "mode"), (dict(order=7), "order"),
                          (dict(overrides=dict(t_final=5.0, attacker_distance=13.0)), "overrides")):
        with pytest.raises(ValueError, match=field):
            optimize_trajectories(OptimizeConfig(**{**base, **change}), checkpoint=tmp_path / "c.pt", resume=True,
                                  progress=False)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_resume_never_unpickles_a_hostile_checkpoint(tmp_path) -> None:
    import os
    import pickle

    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    (tmp_path / "c.pt").write_bytes(pickle.dumps({"problem": Payload()}))
    base = dict(scenario="small_20v5", mode="P2", order=6, overrides=dict(t_final=5.0, attacker_distance=12.0),
                iters=1, stationary_iters=1)
    with pytest.raises(ValueError, match="not a readable optimiser checkpoint"):
        optimize_trajectories(OptimizeConfig(**base), checkpoint=tmp_path / "c.pt", resume=True, progress=False)
    assert not marker.exists()


@pytest.mark.parametrize("bad", [dict(iters=-1), dict(lr=-1.0), dict(lr=float("nan")), dict(time_limit=-1.0),
                                 dict(starts=()), dict(starts=("nope",)), dict(w_attackers=float("nan")),
                                 dict(objective="loss"), dict(layouts=0), dict(dtype="float16"),
                                 dict(p0_select_every=-1), dict(p0_select_runs=1), dict(p0_runs=1),
                                 dict(p0_resample_every=-2), dict(init="plan.npz"), dict(mode="P4")])
def test_config_rejects_bad_values(bad) -> None:
    key = next(iter(bad))
    with pytest.raises(ValueError, match=key if key != "starts" else "start"):
        cfg = OptimizeConfig(scenario="small_20v5", **bad)
        build_objective_for_test(cfg)


def build_objective_for_test(cfg):
    from agents.optimizer import build_objective

    return build_objective(cfg)


def test_adam_undoes_a_step_over_a_cliff_and_halves_its_step() -> None:
    from agents.optimizer import AdamState, adam_iterations

    class Cliff:  # J = -x below x = 1, then a cliff: the minimiser is just short of the edge
        shared = True

        def projection(self, x):
            return x

        def evaluate(self, x, grad=False):
            v = float(x.sum())
            j = np.array([-v if v < 1.0 else 100.0])
            return j, -np.ones_like(x), [dict(objective=float(j[0]))]

    x0 = np.zeros((1, 1, 1))
    obj = Cliff()
    st = adam_iterations(obj, AdamState.start(x0, *obj.evaluate(x0)[::2]), 40, 0.3, 0.3)
    assert st.rejected >= 1 and st.lr_scale[0] < 1.0
    assert -1.0 < st.best_loss[0] <= -0.85  # it crept up to the edge instead of living past it
