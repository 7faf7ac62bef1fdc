"""Plan tracking and receding-horizon re-planning (agents.tracking, agents.mpc)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents import resolve_controller
from agents.bernstein import BernsteinTrajectory
from agents.mpc import RecedingHorizonController
from agents.optimizer import TrajectoryObjective, heuristic_guesses
from agents.tracking import PlanTracker
from agents.trajectory import TrajectoryController
from swarm_env import Simulator, initial_layout, load_scenario

SHORT = dict(t_final=12.0, attacker_distance=16.0)


def _plan(sc, seed: int = 0, order: int = 8) -> BernsteinTrajectory:
    _, dfd = initial_layout(sc, seed, dtype=torch.float64)
    guesses = dict(heuristic_guesses(sc, dfd.numpy(), order))
    return BernsteinTrajectory(torch.as_tensor(guesses["shell r=3 arrive=4"]), sc.t_final)


def _run(sc, ctrl, batch: int = 1, seed: int = 0):
    sim = Simulator(sc, batch, seed=seed, dtype=torch.float64)
    att, dfd = initial_layout(sc, 0, dtype=torch.float64)
    sim.reset(attacker_pos=att, defender_pos=dfd)
    ctrl.reset(sim)
    with torch.no_grad():
        return sim.rollout(ctrl, record_positions=True)


@pytest.mark.parametrize("mode", ["P1", "P2"])
def test_tracking_reproduces_the_open_loop_rollout_where_nothing_deviates(mode: str) -> None:
    # tolerance: the trapezoid rule's drift is O(dt^2) per unit time and the feedback removes it;
    # stated as 1e-3 in position and 1e-4 in every survival probability
    sc = load_scenario("small_20v5", mode=mode, **SHORT)
    plan = _plan(sc)
    h_open = _run(sc, TrajectoryController(plan))
    h_track = _run(sc, PlanTracker(plan))
    assert float((h_open.defender_pos - h_track.defender_pos).abs().max()) < 1e-3
    for name in ("hvu_q", "attacker_q", "defender_q"):
        assert float((getattr(h_open, name) - getattr(h_track, name)).abs().max()) < 1e-4, name
    assert float(h_open.attacker_q[-1].min()) < 0.999  # the defenders do fight: a real comparison


def test_tracking_pulls_a_perturbed_start_onto_the_plan_within_the_box() -> None:
    sc = load_scenario("small_20v5", mode="P1", **SHORT)
    plan = _plan(sc)
    sim = Simulator(sc, 2, seed=0, dtype=torch.float64)
    _, dfd = initial_layout(sc, 0, dtype=torch.float64)
    sim.reset(defender_pos=dfd + torch.tensor([1.5, -1.0, 0.5], dtype=torch.float64))
    ctrl = PlanTracker(plan, check_start=False)
    ctrl.reset(sim)
    gaps = []
    for _ in range(sc.n_steps):
        u = ctrl(sim.state)
        assert float(u.abs().max()) <= sc.defender_max_accel + 1e-12
        sim.step(u)
        s_star, _ = ctrl.targets(float(sim.state.t[0]))
        gaps.append(float((sim.state.defender_pos - s_star).norm(dim=-1).max()))
    assert gaps[0] > 1.0 and gaps[-1] < 0.05 * gaps[0], (gaps[0], gaps[-1])


def test_tracker_refuses_a_plan_made_for_another_layout() -> None:
    sc = load_scenario("small_20v5", mode="P1", **SHORT)
    plan = _plan(sc, seed=0)
    sim = Simulator(sc, 1, seed=0)
    sim.reset(defender_pos=initial_layout(sc, 5)[1])
    with pytest.raises(ValueError, match="check_start=False"):
        PlanTracker(plan).reset(sim)


def _run_to_t3(ctrl, sc, batch: int):
    """``batch`` engagements of layout 0 (float64) stepped by ``ctrl`` to t = 3 s, just before its
    first re-plan; returns the state."""
    sim = Simulator(sc, batch, seed=0, dtype=torch.float64)
    att, dfd = initial_layout(sc, 0, dtype=torch.float64)
    sim.reset(attacker_pos=att, defender_pos=dfd)
    ctrl.reset(sim)
    for _ in range(round(3.0 / sc.dt)):
        sim.step(ctrl(sim.state))
    return sim.state


def test_replan_is_continuous_batched_and_never_worse_in_the_model() -> None:
    sc = load_scenario("small_20v5", mode="P0", **SHORT)
    plan = _plan(sc)
    ctrl = RecedingHorizonController(plan, replan_every=3.0, iters=2, lr=0.2)
    st = _run_to_t3(ctrl, sc, 4)
    u = ctrl(st)  # t = 3: the re-plan happens here, for all 4 engagements at once
    assert len(ctrl.stats) == 1 and ctrl.stats[0]["batch"] == 4 and u.shape == (4, 5, 3)
    assert ctrl.stats[0]["objective_after"] <= ctrl.stats[0]["objective_before"] + 1e-9
    s_star, w_star = ctrl.tracker.targets(3.0)
    assert torch.allclose(s_star, st.defender_pos, atol=1e-9) and torch.allclose(w_star, st.defender_vel, atol=1e-9)
    cp = ctrl.tracker.control_points.double()
    acc = torch.einsum("ij,bmjc->bmic", torch.as_tensor(np.diff(np.eye(cp.shape[2]), 2, axis=0)), cp)
    acc = acc * (cp.shape[2] - 1) * (cp.shape[2] - 2) / (sc.t_final - 3.0) ** 2
    assert float(acc.abs().max()) <= sc.defender_max_accel * (1 + 1e-9)  # the bound holds for all t
    # a model objective built from one engagement alone gives that engagement's plan (not serial,
    # but independent: batching changes nothing)
    obj = TrajectoryObjective.from_state(sc, st.index(1), "P2", order=plan.order, dtype=torch.float64)
    assert obj.batch_size == 1


def test_specs_resolve_plan_and_mpc_with_options(tmp_path) -> None:
    sc = load_scenario("small_20v5", **SHORT)
    path = _plan(sc).save(tmp_path / "trajectory.npz")
    assert isinstance(resolve_controller(f"plan:{path}", sc), PlanTracker)
    ctrl = resolve_controller(f"mpc:{tmp_path}?replan_every=2.5&iters=1", sc)
    assert isinstance(ctrl, RecedingHorizonController) and ctrl.replan_every == 2.5 and ctrl.iters == 1
    assert isinstance(resolve_controller("mpc?iters=0", sc), RecedingHorizonController)
    with pytest.raises(ValueError, match="unknown option"):
        resolve_controller(f"mpc:{path}?replan=2", sc)
    with pytest.raises(FileNotFoundError, match="no trajectory"):
        resolve_controller(f"plan:{tmp_path / 'missing.npz'}", sc)


def test_distinct_states_plan_once_per_group_and_skip_finished_engagements() -> None:
    from dataclasses import replace

    from agents.mpc import _distinct_states

    sc = load_scenario("small_20v5", mode="P0", **SHORT)
    sim = Simulator(sc, 5, seed=0, dtype=torch.float64)
    att, dfd = initial_layout(sc, 0, dtype=torch.float64)
    st = sim.reset(attacker_pos=att, defender_pos=dfd)
    alive = st.attacker_alive.clone()
    alive[2, 3] = False  # engagement 2 lost attacker 3
    q = alive.to(st.attacker_q.dtype)
    hvu_q = st.hvu_q.clone()
    hvu_q[4] = 0.0  # engagement 4's HVU is gone: nothing to decide
    reps, inverse, live = _distinct_states(replace(st, attacker_alive=alive, attacker_q=q, hvu_q=hvu_q))
    assert live.tolist() == [True, True, True, True, False]
    assert len(reps) == 2 and inverse[0] == inverse[1] == inverse[3] != inverse[2]
    # equal flags but different positions: the moved engagement is a group of its own, the rest one group
    moved = st.attacker_pos.clone()
    moved[1] += 0.5
    reps, inverse, _ = _distinct_states(replace(st, attacker_pos=moved))
    assert reps.tolist() == [0, 1] and inverse.tolist() == [0, 1, 0, 0, 0]
    # groups are numbered by their first member in batch order, whatever the sort order of their states
    moved[0] += 1.0
    reps, inverse, _ = _distinct_states(replace(st, attacker_pos=moved))
    assert reps.tolist() == [0, 1, 2] and inverse.tolist() == [0, 1, 2, 2, 2]


def test_mpc_initial_guess_is_planned_once_per_distinct_layout() -> None:
    sc = load_scenario("small_20v5", mode="P0", **SHORT)
    sim = Simulator(sc, 4, seed=0, dtype=torch.float64)
    att = torch.stack([initial_layout(sc, s, dtype=torch.float64)[0] for s in (0, 0, 1, 0)])
    dfd = initial_layout(sc, 0, dtype=torch.float64)[1].expand(4, -1, -1)
    sim.reset(attacker_pos=att, defender_pos=dfd)
    ctrl = RecedingHorizonController(None, replan_every=100.0, iters=1, order=8)
    ctrl.reset(sim)
    assert ctrl.stats[0]["kind"] == "initial_guess" and ctrl.stats[0]["planned"] == 2
    cp = ctrl.tracker.control_points
    assert torch.equal(cp[0], cp[1]) and torch.equal(cp[0], cp[3]) and not torch.equal(cp[0], cp[2])
    # the same plans as each layout planned alone
    for k, s in ((0, 0), (2, 1)):
        one = Simulator(sc, 1, seed=0, dtype=torch.float64)
        a1, _ = initial_layout(sc, s, dtype=torch.float64)
        one.reset(attacker_pos=a1[None], defender_pos=initial_layout(sc, 0, dtype=torch.float64)[1][None])
        alone = RecedingHorizonController(None, replan_every=100.0, iters=1, order=8)
        alone.reset(one)
        assert torch.allclose(alone.tracker.control_points[0], cp[k], atol=1e-9)


def test_mpc_plans_of_identical_engagements_equal_a_single_engagement() -> None:
    sc = load_scenario("small_20v5", mode="P1", **SHORT)
    plan = _plan(sc)
    cps = []
    for batch in (1, 3):
        ctrl = RecedingHorizonController(plan, replan_every=2.0, iters=1, lr=0.2)
        _run(sc, ctrl, batch=batch)
        assert ctrl.stats[0]["planned"] == 1  # the deterministic engagements are one state
        cps.append(ctrl.tracker.control_points)
    assert torch.allclose(cps[0][0], cps[1][2], atol=1e-10) and torch.allclose(cps[1][0], cps[1][1])


def test_mpc_in_chunks_plans_exactly_as_in_one_batch() -> None:
    sc = load_scenario("small_20v5", mode="P0", **SHORT)
    plan = _plan(sc)
    cps = []
    for max_batch in (64, 2):
        ctrl = RecedingHorizonController(plan, replan_every=3.0, iters=1, lr=0.2, max_batch=max_batch)
        _run(sc, ctrl, batch=6, seed=3)
        cps.append(ctrl.tracker.control_points)
    assert torch.allclose(cps[0], cps[1], atol=1e-9)


def test_tracker_step_rows_equal_the_basis_at_each_step_time() -> None:
    """The per-plan table of basis rows (built once per set_plans) is the basis at t = k dt, and a
    step past the table still evaluates (a rollout longer than the scenario's)."""
    sc = load_scenario("small_20v5", mode="P2", **SHORT)
    tr = PlanTracker(_plan(sc), check_start=False)
    sim = Simulator(sc, 2, seed=0, dtype=torch.float64)
    tr.reset(sim)
    tr.set_plans(tr.control_points.clone(), 1.3)  # a re-planned rest from t = 1.3
    for k in (0, 26, 27, 100, sim.n_steps, sim.n_steps + 5):
        pos, vel = tr._step_rows(k)
        t = np.array([k * sim.dt, (k + 1) * sim.dt])
        np.testing.assert_allclose(pos.numpy(), tr._rows(t[:1], 0)[0].numpy(), rtol=0, atol=1e-14)
        np.testing.assert_allclose(vel.numpy(), tr._rows(t, 1).numpy(), rtol=0, atol=1e-14)
    assert tr._grid is not None and tr._grid[0].shape[0] == sim.n_steps + 2
    tr.set_plans(tr.control_points.clone(), 2.0)
    assert tr._grid is None  # a new plan: a new table


@pytest.mark.parametrize("iters", [0, 1, 2])
def test_replan_scores_the_warm_start_without_a_rollout_of_its_own(iters: int) -> None:
    """A re-plan of ``iters`` iterations costs iters gradient rollouts + one forward; its
    objective_before is the warm start's J (as a separate evaluation gives it)."""
    sc = load_scenario("small_20v5", mode="P0", **SHORT)
    ctrl = RecedingHorizonController(_plan(sc), replan_every=3.0, iters=iters, lr=0.2)
    st = _run_to_t3(ctrl, sc, 3)
    warm = ctrl.tracker.control_points.detach().double().numpy()
    ctrl(st)  # the re-plan at t = 3
    info = ctrl.stats[0]
    assert info["rollouts"] == iters + 1
    from agents.bernstein import subdivide

    obj = ctrl._objective(st.index(torch.as_tensor([0])), ctrl.window)
    x0 = obj.projection(subdivide(warm[:1], 3.0 / sc.t_final, axis=-2)[..., 2:, :])
    assert info["planned"] == 1 and abs(obj.evaluate(x0)[0][0] - info["objective_before"]) < 1e-9
    assert info["objective_after"] <= info["objective_before"] + 1e-12
