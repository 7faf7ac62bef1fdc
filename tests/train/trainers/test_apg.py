"""`swarm train` with algo: apg: run folder, learning, kill -9 and resume, the config schema."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from agents import resolve_controller
from agents.feedback import APGController, load_apg_policy
from swarm_env import Simulator, load_scenario
from train.config import ConfigError, TrainConfig, load_train_config
from train.evaluation import evaluate_controller
from train.trainers import train
from train.trainers.apg import APGBatches, apg_loss

from .._resume import assert_kill9_resume_equals_uninterrupted

ROOT = Path(__file__).resolve().parents[3]
TINY = dict(name="apg_tiny", scenario="small_20v5", scenario_overrides=dict(t_final=8.0, attacker_distance=12.0),
            algo="apg", apg=dict(iterations=6, layouts=3, layout_pool=4, lr=3e-3, window=40),
            policy=dict(net_arch=[16]), eval=dict(freq=3, episodes=16, mode="P0"), checkpoint=dict(freq=2, keep=2),
            torch_threads=1)


def _state(path: Path) -> dict:
    return torch.load(path, weights_only=True)["state_dict"]


def test_apg_run_folder_learns_and_is_a_controller(tmp_path) -> None:
    cfg = TrainConfig(**TINY)
    res = train(cfg, tmp_path / "run", progress=False)
    run = tmp_path / "run"
    for f in ("config.yaml", "command.txt", "versions.json", "policy.pt", "best_policy.pt", "best.json",
              "eval_history.json", "results.json", "checkpoints/checkpoint.json"):
        assert (run / f).exists(), f
    assert list((run / "tb" / "run_1").glob("events.out.tfevents.*"))
    hist = json.loads((run / "eval_history.json").read_text())
    assert [h["timesteps"] for h in hist] == [3, 6] and hist[-1]["final"]
    assert hist[-1]["engagement_seconds"] == 6 * 3 * 8.0 and hist[-1]["train_wall_s"] > 0
    assert res["iterations"] == 6 and res["final_eval"]["runs"] == 16
    # the trained policy lowers J on its training batch (from the zero policy's)
    sc = load_scenario("small_20v5", mode="P2", t_final=8.0, attacker_distance=12.0)
    batches = APGBatches(cfg, sc)
    sim = Simulator(sc, 3, seed=0)

    def j(ctrl) -> float:
        sim.reset(attacker_pos=batches.attackers(0), defender_pos=batches.defenders)
        ctrl.reset(sim)
        with torch.no_grad():
            return float(apg_loss(sim, ctrl, None, 1.0, 0.0)[0].mean())

    trained = APGController.from_config(cfg, load_apg_policy(run / "policy.pt", cfg))
    assert j(trained) < j(APGController.from_config(cfg)) - 0.1
    # the folder is a controller spec, evaluated like any other
    ctrl = resolve_controller(str(run))
    assert isinstance(ctrl, APGController)
    out = evaluate_controller(ctrl, sc, mode="P0", runs=8, seed=1)
    assert 0.0 <= out["hvu_survival"]["mean"] <= 1.0
    # a finished run is not trained again
    again = train(cfg, run, resume=True, progress=False)
    assert again == res


def test_apg_batches_come_from_training_layouts_and_cycle() -> None:
    from swarm_env.sim.rng import is_heldout_layout

    cfg = TrainConfig(**TINY)
    b = APGBatches(cfg, load_scenario("small_20v5", t_final=8.0, attacker_distance=12.0))
    seeds = [b.seeds(i) for i in range(4)]
    assert all(s[0] == 0 for s in seeds)  # the nominal layout first
    assert seeds[0][1:] == b.pool[:2] and seeds[1][1:] == b.pool[2:4] and seeds[2][1:] == b.pool[:2]
    assert not any(is_heldout_layout(x) for s in seeds for x in s[1:])


def test_apg_resume_after_kill_9_equals_an_uninterrupted_run(tmp_path) -> None:
    assert_kill9_resume_equals_uninterrupted(tmp_path, TINY)


def test_apg_config_schema() -> None:
    cfg = load_train_config(ROOT / "configs" / "train" / "apg_small.yaml")
    assert cfg.algo == "apg" and cfg.apg.layouts >= 2
    with pytest.raises(ConfigError, match="algo_kwargs"):
        load_train_config({**TINY, "algo_kwargs": {"gamma": 0.9}})
    with pytest.raises(ConfigError, match=r"apg\.window"):
        load_train_config({**TINY, "apg": {"window": 0}})
    with pytest.raises(ConfigError, match=r"unknown key 'apg\.batch'"):
        load_train_config({**TINY, "apg": {"batch": 3}})
    with pytest.raises(ConfigError, match=r"attacker_layouts needs env\.layout_seed"):
        load_train_config({**TINY, "env": {"attacker_layouts": 3}})


def test_batch_loss_log_mean_is_the_log_of_the_batch_mean_loss_probability() -> None:
    """aggregate='log_mean': log mean(1 - e^-H) - w log mean D + w_def mean lost over the kept
    engagements; its gradient weights each engagement by its share of the expected losses."""
    from train.trainers.apg import batch_loss

    log_h = torch.tensor([1e-12, 0.3, 2.0, 5.0], dtype=torch.float64).log().requires_grad_(True)
    h = log_h.exp()
    d = torch.tensor([3.0, 5.0, 7.0, 11.0], dtype=torch.float64)
    lost = torch.tensor([0.5, 1.0, 1.5, 2.0], dtype=torch.float64)
    terms = dict(log_h0=log_h, log_d=d.log(), lost=lost)
    keep = torch.tensor([1.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    j = terms["log_h0"] - terms["log_d"]
    got = batch_loss(j, terms, keep, "log_mean", 1.0, 0.5)
    on = slice(0, 3)
    want = torch.log((1 - torch.exp(-h[on])).mean()) - torch.log(d[on].mean()) + 0.5 * lost[on].mean()
    assert float(got) == pytest.approx(float(want), rel=1e-12)
    (g,) = torch.autograd.grad(got, log_h)  # per relative change of each hazard (mean_log: 1/3 each)
    assert g[3] == 0 and 0 < g[0] < 1e-9 < g[1]  # the safe engagement pulls ~nothing, the one in the balance does
    mean_log = batch_loss(j, terms, keep, "mean_log", 1.0, 0.0)
    assert float(mean_log) == pytest.approx(float(j[on].mean()), rel=1e-12)
    with pytest.raises(ValueError, match="aggregate"):
        batch_loss(j, terms, keep, "median", 1.0, 0.0)


def test_p0_branch_starts_the_differentiable_mode_from_a_realised_p0_state() -> None:
    """apg.branch_p0: the P2 simulator starts where a P0 realisation of the current policy stands at
    a decision time drawn from (seed, iteration); Q is the realised alive flags, the HVU's log Q is
    counted from the branch, and engagements already decided get weight 0."""
    from train.trainers.apg import p0_branch

    cfg = TrainConfig(**{**TINY, "scenario_overrides": dict(t_final=8.0, attacker_distance=12.0, lambda_a=2.0),
                         "apg": {**TINY["apg"], "branch_p0": True, "branch_window": 40}})
    sc = load_scenario("small_20v5", **cfg.scenario_overrides)
    batches = APGBatches(cfg, sc.replace(mode="P2"))
    ctrl = APGController.from_config(cfg)
    sim0 = Simulator(sc.replace(mode="P0"), batch_size=3, seed=0)
    sim = Simulator(sc.replace(mode="P2"), batch_size=3, seed=0)
    steps = set()
    for it in range(4):
        keep = p0_branch(sim0, sim, ctrl, batches, cfg, it)
        st, st0 = sim.state, sim0.state
        k = int(st.step.max())
        steps.add(k)
        assert k % 10 == 0 and torch.equal(st.step, st0.step)  # a decision time, the P0 run's own
        assert torch.equal(st.attacker_q, st0.attacker_alive.to(st.attacker_q.dtype))
        assert torch.equal(st.defender_q, st0.defender_alive.to(st.defender_q.dtype))
        assert torch.equal(st.defender_pos, st0.defender_pos) and float(st.hvu_log_q.abs().max()) == 0.0
        assert torch.equal(keep.bool(), st0.hvu_alive & st0.attacker_alive.any(-1))
        again = Simulator(sc.replace(mode="P2"), batch_size=3, seed=0)
        p0_branch(Simulator(sc.replace(mode="P0"), batch_size=3, seed=0), again, ctrl, batches, cfg, it)
        assert torch.equal(again.state.defender_pos, st.defender_pos)  # a pure function of (seed, iteration)
    assert len(steps) > 1  # the branch time varies with the iteration
