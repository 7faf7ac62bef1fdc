"""P0 validation of the optimiser's iterates, the P0 objective's estimator, interrupts and resumes."""

from __future__ import annotations

import math
import signal

import numpy as np
import pytest
import torch

from agents.optimizer import (
    P0_OBJECTIVE_SEED,
    P0_VALIDATION_SEED,
    OptimizeConfig,
    P0Objective,
    P0Validator,
    TimeLimitReached,
    TrajectoryObjective,
    optimize_trajectories,
)
from agents.optimizer.p0 import stream_keys
from swarm_env import load_scenario

# a fight within 4 s: 6 attackers 4 from the HVU, 2 defenders 3 from it, lethal weapons; the HVU
# survives about 2 runs in 3, the attackers and defenders are removed in most runs
FIGHT = dict(n_attackers=6, n_defenders=2, t_final=4.0, attacker_distance=4.0, attacker_spread=3.0,
             defender_radius=3.0, lambda_a=0.3, lambda_d=0.6)
TINY = dict(t_final=5.0, attacker_distance=12.0)


def _fight(order: int = 3) -> tuple[TrajectoryObjective, np.ndarray]:
    base = TrajectoryObjective(load_scenario("small_20v5", **FIGHT), "P2", 1, order, "float64")
    return base, base.projection(base.stationary_free() + 0.5)


def test_validation_and_objective_streams_are_disjoint_from_every_evaluation_seed() -> None:
    import argparse

    from train.commands._args import seed as cli_seed

    for s in (P0_VALIDATION_SEED, P0_OBJECTIVE_SEED):  # no command line can name them
        with pytest.raises(argparse.ArgumentTypeError):
            cli_seed(str(s))
    assert P0_VALIDATION_SEED != P0_OBJECTIVE_SEED
    val = stream_keys(P0_VALIDATION_SEED, 1000)
    obj = set().union(*(stream_keys(P0_OBJECTIVE_SEED - e, 256) for e in range(4)))
    assert len(val) == 1000 and not val & obj
    evaluation = set().union(*(stream_keys(s, 1000) for s in range(30)))
    assert not val & evaluation and not obj & evaluation


def test_rao_blackwell_survival_agrees_with_the_indicator_and_has_less_spread() -> None:
    base, x = _fight()
    v = P0Validator(base, 400)
    r = v(x)
    assert 0.2 < r["survival"] < 0.95  # a real test: the HVU is at risk
    se_ind = math.sqrt(r["survival"] * (1 - r["survival"]) / r["runs"])
    assert abs(r["survival"] - r["survival_rb"]) < 4 * se_ind
    assert r["se_rb"] < se_ind
    # common random numbers: the same plan gives the same number, another plan another one
    assert v(x) == r
    assert v(x + 0.3 * np.sign(x))["survival_rb"] != r["survival_rb"]


def test_validator_rollout_equals_the_stepwise_paths() -> None:
    """The validator flies plans with the simulator's rollout (the fused native step where built);
    p0_paths steps the torch physics one step at a time: same draws, same flags, same log r."""
    from agents.optimizer.p0 import p0_paths

    base, x = _fight()
    v = P0Validator(base, 64)
    r = v(x)
    b = v._batch
    with torch.no_grad():
        out = p0_paths(b.sim, b.start, b.grid(torch.as_tensor(x, dtype=b.base.dtype)))
    n = b.sim.batch_size
    assert r["survival"] == float(out["alive"].double().sum()) / n
    rb = float(out["log_r"].double().exp().mean())
    assert abs(r["survival_rb"] - rb) <= 1e-12
    assert r["attackers_destroyed"] == float(out["attackers_destroyed"].double().mean())


def test_p0_objective_reports_its_sample_and_a_finite_gradient() -> None:
    base, x = _fight()
    p = P0Objective(base, 64)
    j, g, infos = p.evaluate(x, grad=True)
    assert g.shape == x.shape and np.all(np.isfinite(g)) and np.abs(g).max() > 0
    assert j[0] == pytest.approx(1 - infos[0]["p0_survival_rb"])
    j2, _, _ = p.evaluate(x)  # one fixed sample: the same J
    assert j2[0] == pytest.approx(j[0], abs=1e-12)
    with pytest.raises(ValueError, match="runs"):
        P0Objective(base, 1)


@pytest.mark.slow
def test_p0_gradient_is_unbiased_against_finite_differences_of_the_monte_carlo_estimate() -> None:
    """The pathwise + score estimator against a central difference of S = E_P0[R] along one direction.

    The difference uses 6,000 realisations with common random numbers; the estimator 8 batches of
    200 from other seeds. Unbiased: within 4 combined standard errors; the pathwise part alone
    (no score term) misses the removal events and is off by many."""
    base, x = _fight()
    rng = np.random.default_rng(3)
    d = rng.normal(size=x.shape)
    d /= np.linalg.norm(d)
    eps = 0.05
    big = P0Objective(base, 6000, seed=-12345)
    _, _, ip = big.estimate(x + eps * d)
    _, _, im = big.estimate(x - eps * d)
    diff = (ip["r"] - im["r"]) / (2 * eps)  # dS/dd = -dJ/dd
    fd, fd_se = diff.mean(), diff.std(ddof=1) / math.sqrt(len(diff))
    full, path, plain = [], [], []
    for k in range(8):
        p = P0Objective(base, 200, seed=-50_000 - k)
        full.append(-float((p.estimate(x, grad=True)[1] * d).sum()))
        path.append(-float((p.estimate(x, grad=True, score=False)[1] * d).sum()))
        plain.append(-float((p.estimate(x, grad=True, baseline=False)[1] * d).sum()))
    full, path, plain = np.array(full), np.array(path), np.array(plain)
    se = math.sqrt(full.var(ddof=1) / len(full) + fd_se**2)
    print(f"\nFD of the MC estimate {fd:.4f} +- {fd_se:.4f} (6,000 runs, eps {eps}); estimator (8 x 200 runs): "
          f"with baseline {full.mean():.4f} (sd {full.std(ddof=1):.4f}), without {plain.mean():.4f} "
          f"(sd {plain.std(ddof=1):.4f}), pathwise part only {path.mean():.4f} (sd {path.std(ddof=1):.4f})")
    assert abs(full.mean() - fd) < 4 * se, (full.mean(), fd, se)
    assert abs(fd) > 4 * fd_se  # the direction matters: a real test
    assert abs(path.mean() - fd) > 4 * math.sqrt(path.var(ddof=1) / len(path) + fd_se**2), (path.mean(), fd)


def test_selection_returns_the_best_iterate_under_p0_and_keeps_every_validated_one(tmp_path) -> None:
    cfg = OptimizeConfig(scenario="small_20v5", mode="P2", order=4, starts=("stationary",), stationary_iters=4,
                         lr=1.0, overrides=TINY, p0_select_every=2, p0_select_runs=20)
    res = optimize_trajectories(cfg, progress=False)
    rows = res.selection["rows"]
    assert {(r["start"], r["it"]) for r in rows} >= {("stationary", 0), ("stationary", 2), ("stationary", 4)}
    best = max(rows, key=lambda r: (r["p0_survival_rb"], -r["objective"]))
    assert res.selection["chosen"] == best
    assert res.trajectory.meta["p0_validation"]["it"] == best["it"]
    v = P0Validator(res.objective, 20)
    assert v(res.x)["survival_rb"] == pytest.approx(best["p0_survival_rb"])
    assert OptimizeConfig().p0_select_every == 0  # library default: the model's best (swarm optimize: 5)


def test_screened_selection_flies_the_finalists_on_all_draws_and_returns_the_best_of_them(tmp_path) -> None:
    cfg = OptimizeConfig(scenario="small_20v5", mode="P2", order=4, starts=("stationary",), stationary_iters=6,
                         lr=1.0, overrides=TINY, p0_select_every=1, p0_select_runs=40, p0_screen_runs=10,
                         p0_finalists=2)
    assert cfg.p0_screening
    res = optimize_trajectories(cfg, progress=False)
    rows = res.selection["rows"]
    screen = [r for r in rows if r["stage"] == "screen"]
    final = [r for r in rows if r["stage"] == "final"]
    assert {r["it"] for r in screen} == set(range(7)) and all(r["p0_runs"] == 10 for r in screen)
    top = sorted(screen, key=lambda r: (r["p0_survival_rb"], -r["objective"]), reverse=True)[:2]
    assert {r["it"] for r in final} == {r["it"] for r in top}  # the screen's 2 best, on all 40 draws
    assert all(r["p0_runs"] == 40 for r in final)
    best = max(final, key=lambda r: (r["p0_survival_rb"], -r["objective"]))
    assert res.selection["chosen"] == best and res.selection["screen_runs"] == 10
    assert P0Validator(res.objective, 40)(res.x)["survival_rb"] == pytest.approx(best["p0_survival_rb"])
    assert P0Validator(res.objective, 10)(res.x)["survival_rb"] == pytest.approx(
        next(r["p0_survival_rb"] for r in screen if r["it"] == best["it"]))
    from train.commands.optimize import write_selection

    write_selection(res, tmp_path)
    assert "stage" in (tmp_path / "p0_selection.csv").read_text().splitlines()[0]


@pytest.mark.parametrize("bad", [dict(p0_screen_runs=1), dict(p0_screen_runs=-1), dict(p0_finalists=0)])
def test_screen_settings_are_checked(bad) -> None:
    with pytest.raises(ValueError, match=next(iter(bad))):
        OptimizeConfig(**bad)


def _interrupting(monkeypatch, at: int, how: str) -> None:
    """Make the ``at``-th gradient evaluation send SIGINT (``signal``) or raise KeyboardInterrupt."""
    calls = {"n": 0}
    orig = TrajectoryObjective.evaluate

    def evaluate(self, x, grad=False):
        if grad:
            calls["n"] += 1
            if calls["n"] == at:
                if how == "signal":
                    signal.raise_signal(signal.SIGINT)
                else:
                    raise KeyboardInterrupt
        return orig(self, x, grad)

    monkeypatch.setattr(TrajectoryObjective, "evaluate", evaluate)


@pytest.mark.parametrize("how", ["signal", "raise"])
def test_interrupt_before_the_first_checkpoint_keeps_the_run_and_resume_finishes_it(tmp_path, monkeypatch, how) -> None:
    cfg = OptimizeConfig(scenario="small_20v5", mode="P2", order=4, starts=("stationary",), stationary_iters=4,
                         lr=1.0, overrides=TINY, checkpoint_every=5)
    ref = optimize_trajectories(cfg, progress=False)
    ckpt = tmp_path / "c.pt"
    with monkeypatch.context() as m:
        _interrupting(m, 3, how)
        with pytest.raises(KeyboardInterrupt):
            optimize_trajectories(cfg, checkpoint=ckpt, progress=False)
    assert ckpt.exists()  # interrupted at iteration 2 or 3 of 4, before checkpoint_every = 5
    state = torch.load(ckpt, weights_only=True)
    assert state["adam"]["it"] in (2, 3) and state["start_idx"] == 0
    res = optimize_trajectories(cfg, checkpoint=ckpt, resume=True, progress=False)
    assert res.info["objective"] == pytest.approx(ref.info["objective"], rel=1e-6)
    assert np.allclose(res.x, ref.x, atol=1e-6)


def test_resume_without_a_checkpoint_says_so(tmp_path) -> None:
    cfg = OptimizeConfig(scenario="small_20v5", order=4, starts=("stationary",), stationary_iters=1, overrides=TINY)
    with pytest.raises(FileNotFoundError, match="nothing to resume"):
        optimize_trajectories(cfg, checkpoint=tmp_path / "none.pt", resume=True, progress=False)


def test_cli_resume_on_a_folder_without_a_checkpoint_fails_with_one_line(tmp_path, capsys) -> None:
    from train.cli import main

    rc = main(["optimize", "--scenario", "small_20v5", "--order", "5", "--iters", "1", "--out", str(tmp_path / "o"),
               "--resume", "--no-progress", "--set", "t_final=5"])
    assert rc == 2 and "nothing to resume" in capsys.readouterr().err


def test_time_limit_is_a_safety_stop_that_fails_loudly(tmp_path) -> None:
    cfg = OptimizeConfig(scenario="small_20v5", order=4, starts=("stationary",), stationary_iters=50, overrides=TINY,
                         time_limit=1e-3)
    with pytest.raises(TimeLimitReached, match="iteration budget"):
        optimize_trajectories(cfg, checkpoint=tmp_path / "c.pt", progress=False)
    assert (tmp_path / "c.pt").exists()


def test_p0_mode_starts_from_a_plan_file_and_refuses_a_mismatched_one(tmp_path) -> None:
    base = OptimizeConfig(scenario="small_20v5", order=4, starts=("stationary",), stationary_iters=1, overrides=TINY)
    plan = optimize_trajectories(base, progress=False).trajectory
    plan.save(tmp_path / "plan.npz")
    cfg = OptimizeConfig(**{**base.__dict__, "mode": "P0", "starts": ("init",), "init": str(tmp_path / "plan.npz"),
                            "p0_runs": 8, "iters": 1, "p0_select_every": 1, "p0_select_runs": 8})
    res = optimize_trajectories(cfg, progress=False)
    assert res.trajectory.meta["mode"] == "P0" and res.objective.mode == "P0"
    assert 0.0 <= res.info["objective"] <= 1.0 and len(res.selection["rows"]) >= 2
    from train.commands.optimize import results_dict, write_selection  # what swarm optimize --mode P0 writes

    assert results_dict(res)["mode"] == "P0"
    write_selection(res, tmp_path)
    for f in ("p0_selection.csv", "p0_selection.json", "p0_selection.png", "trajectory_model_best.npz"):
        assert (tmp_path / f).exists(), f
    with pytest.raises(ValueError, match="order"):
        optimize_trajectories(OptimizeConfig(**{**cfg.__dict__, "order": 5}), progress=False)
    with pytest.raises(ValueError, match="init"):
        OptimizeConfig(**{**cfg.__dict__, "init": None})
