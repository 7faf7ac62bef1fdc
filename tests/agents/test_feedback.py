"""Differentiable feedback policies (agents.feedback) and the factored objective (agents.optimizer)."""

from __future__ import annotations

import pytest
import torch

from agents import resolve_controller
from agents.bernstein import BernsteinTrajectory
from agents.feedback import APGController, FeedbackPolicy, load_apg_policy, save_apg_policy
from agents.optimizer import TrajectoryObjective, heuristic_guesses
from agents.tracking import PlanTracker
from agents.trajectory import TrajectoryController
from swarm_env import Simulator, initial_layout, load_scenario
from train.config import TrainConfig
from train.evaluation import evaluate_controller
from train.trainers.apg import apg_loss

SHORT = dict(t_final=12.0, attacker_distance=16.0)


def _plan_file(tmp_path, sc) -> str:
    _, dfd = initial_layout(sc, 0, dtype=torch.float64)
    guesses = dict(heuristic_guesses(sc, dfd.numpy(), 8))
    path = tmp_path / "trajectory.npz"
    BernsteinTrajectory(torch.as_tensor(guesses["shell r=3 arrive=4"]), sc.t_final, {"layout_seed": 0}).save(path)
    return str(path)


def _controller(sc, residual=None, lookahead=None, net=(16,), seed=0) -> APGController:
    dim = APGController.obs_dim(sc, 8, 4, lookahead is not None)
    torch.manual_seed(seed)
    return APGController(FeedbackPolicy(dim, list(net)), residual=residual, plan_lookahead=lookahead)


def test_zero_correction_is_plan_tracking_and_scores_the_open_loop_plan_in_p0(tmp_path) -> None:
    # the untrained residual policy IS the plan tracker (same P0 draws, every run identical), and the
    # tracker scores what the open-loop plan scores on those draws: training starts from the plan
    sc = load_scenario("small_20v5", **SHORT)
    plan = _plan_file(tmp_path, sc)
    ctrl = _controller(sc, residual=f"plan:{plan}", lookahead=2.0)
    kw = dict(mode="P0", runs=64, seed=3, layout_seed=0, dtype=torch.float64)
    r_apg = evaluate_controller(ctrl, sc, record_positions=True, **kw)
    r_track = evaluate_controller(PlanTracker(BernsteinTrajectory.load(plan)), sc, record_positions=True, **kw)
    r_open = evaluate_controller(TrajectoryController(BernsteinTrajectory.load(plan)), sc, **kw)
    assert r_apg["positions"]["defender_pos"].tolist() == r_track["positions"]["defender_pos"].tolist()
    assert r_apg["hvu_survival"] == r_track["hvu_survival"] == r_open["hvu_survival"]
    assert r_apg["attackers_destroyed"] == r_track["attackers_destroyed"]
    assert 0.0 < r_apg["attackers_destroyed"]["mean"]  # the plan does fight in this short scenario
    # a non-zero correction changes the behaviour (the comparison above is not vacuous)
    with torch.no_grad():
        ctrl.policy.net[-1].bias.fill_(0.5)
    moved = evaluate_controller(ctrl, sc, record_positions=True, **kw)
    assert abs(moved["positions"]["defender_pos"] - r_track["positions"]["defender_pos"]).max() > 0.1


def test_the_policy_decides_every_action_repeat_steps_and_dead_defenders_stop() -> None:
    sc = load_scenario("small_20v5", mode="P0", t_final=2.0)
    ctrl = _controller(sc)
    with torch.no_grad():
        ctrl.policy.net[-1].bias.copy_(torch.tensor([0.3, -0.2, 0.1]))
    calls = []
    forward = ctrl.policy.forward
    ctrl.policy.forward = lambda obs: calls.append(obs.shape) or forward(obs)
    sim = Simulator(sc, 2, seed=0)
    sim.reset()
    ctrl.reset(sim)
    st = sim.state
    alive = st.defender_alive.clone()
    alive[0, 1] = False
    st = type(st)(**{**st.__dict__, "defender_alive": alive})
    u = ctrl(st)
    assert u[0, 1].abs().max() == 0 and torch.allclose(u[0, 0], torch.tensor([0.3, -0.2, 0.1]).tanh())
    assert ctrl.observe(st)[0, 1].abs().max() == 0
    sim.rollout(ctrl, n_steps=sc.n_steps)
    assert len(calls) == 1 + sc.n_steps // 10  # the call above, then one per 0.5 s decision


@pytest.mark.parametrize("window", [None, 60])
def test_policy_gradient_through_the_simulator_matches_finite_differences(window) -> None:
    # the exact gradient of J w.r.t. the weights (window=None) against central differences in
    # float64; a truncated window gives the same J and a gradient that differs from the full one.
    # The step is small because J is rough: the cohesion force jumps at r = d1 (g_I(d1) != 0), so
    # central differences over 1e-4 already straddle jumps (they agree with the gradient at 1e-6)
    sc = load_scenario("small_20v5", mode="P2", **SHORT)
    att, dfd = initial_layout(sc, 0, dtype=torch.float64)
    ctrl = _controller(sc, net=(8,), seed=1)
    ctrl.policy.double()
    with torch.no_grad():
        ctrl.policy.net[-1].weight.normal_(0, 0.3)
    sim = Simulator(sc, 2, seed=0, dtype=torch.float64)

    def j(with_window=None) -> torch.Tensor:
        sim.reset(attacker_pos=torch.stack([att, att.flip(0)]), defender_pos=dfd)
        ctrl.reset(sim)
        return apg_loss(sim, ctrl, with_window, 1.0, 0.5)[0].mean()

    params = list(ctrl.policy.parameters())
    ctrl.policy.zero_grad()
    j_w = j(window)
    j_w.backward()
    g = [p.grad.clone() for p in params]
    torch.manual_seed(5)
    d = [torch.randn_like(p) for p in params]
    eps = 1e-6
    with torch.no_grad():
        for p, v in zip(params, d):
            p.add_(eps * v)
        jp = j()
        for p, v in zip(params, d):
            p.sub_(2 * eps * v)
        jm = j()
        for p, v in zip(params, d):
            p.add_(eps * v)
        j_full = j()
    fd = float(jp - jm) / (2 * eps)
    an = sum(float((gi * v).sum()) for gi, v in zip(g, d))
    assert float(j_w.detach()) == pytest.approx(float(j_full), rel=1e-12)
    if window is None:
        assert an == pytest.approx(fd, rel=1e-4, abs=1e-8)
        assert abs(fd) > 1e-3
    else:
        assert an != pytest.approx(fd, rel=1e-3)


def test_the_factored_objective_is_the_optimisers() -> None:
    # agents.optimizer's J per engagement equals log_hazard_objective of apg_loss on the same positions
    sc = load_scenario("small_20v5", mode="P2", **SHORT)
    obj = TrajectoryObjective(sc, "P2", 0, order=8, dtype="float64", w_defenders=0.3)
    x = obj.stationary_free()
    j_opt = obj.evaluate(x)[0][0]

    class Still:
        def reset(self, sim): pass
        def detach(self): pass
        def __call__(self, st): return torch.zeros_like(st.defender_pos)

    obj.sim.set_state(obj.start)
    j_apg = apg_loss(obj.sim, Still(), None, 1.0, 0.3)[0]
    assert float(j_apg[0]) == pytest.approx(j_opt, rel=1e-9)


def test_policy_files_round_trip_and_foreign_files_are_refused(tmp_path) -> None:
    cfg = TrainConfig(algo="apg", policy=dict(net_arch=[8]))
    from agents.feedback import build_policy

    pol = build_policy(cfg)
    with torch.no_grad():
        pol.net[-1].bias.fill_(0.25)
    torch.save(save_apg_policy(pol), tmp_path / "policy.pt")
    back = load_apg_policy(tmp_path / "policy.pt", cfg)
    assert torch.equal(back.net[-1].bias, pol.net[-1].bias)
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not an apg policy file"):
        load_apg_policy(tmp_path / "other.pt", cfg)
    with pytest.raises(ValueError, match="architecture"):
        load_apg_policy(tmp_path / "policy.pt", cfg.model_copy(update={"policy": cfg.policy.model_copy(
            update={"net_arch": [16]})}))
    (tmp_path / "config.yaml").write_text("train: {algo: apg, policy: {net_arch: [8]}}\n")
    ctrl = resolve_controller(str(tmp_path))
    assert isinstance(ctrl, APGController) and torch.equal(ctrl.policy.net[-1].bias, pol.net[-1].bias)


def test_plan_features_need_a_plan_and_the_observation_size_is_checked(tmp_path) -> None:
    sc = load_scenario("small_20v5", **SHORT)
    with pytest.raises(ValueError, match="needs a residual plan"):
        _controller(sc, lookahead=1.0)
    ctrl = _controller(sc, residual="greedy", lookahead=1.0)
    sim = Simulator(sc, 1, seed=0)
    sim.reset()
    with pytest.raises(ValueError, match="not a plan"):
        ctrl.reset(sim)
    wrong = APGController(FeedbackPolicy(7, [4]))
    with pytest.raises(ValueError, match="expects observations of size 7"):
        wrong.reset(sim)
