"""float32 objective gradients through the native step in the regimes where survival weights underflow."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from agents.optimizer.objective import TrajectoryObjective
from swarm_env import Simulator
from swarm_env.sim.kernels import native_step
from swarm_env.sim.tasks import Task

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.skipif(not native_step.available(), reason=f"native step: {native_step.status()}")
def test_log_hazard_gradient_is_finite_when_every_defender_is_destroyed():
    """Regression: the benchmark's per-draw plan on paper_100v25 (sigma_a 2.45, training draw 1002)
    reached, at Adam iteration 7, a plan under which all 25 defenders are lost and the HVU's
    survival is 1e-8 (P2). The native step's float32 gradient of the log-hazard objective was NaN in
    all 450 entries (the torch step's and float64's finite), and the optimiser stopped. The plan is
    saved as tests/agents/data/plan_all_defenders_lost.npy; the gradient must be finite and near
    float64's."""
    suite = yaml.safe_load((ROOT / "configs" / "suites" / "paper_calibrated.yaml").read_text())
    data = dict(next(t for t in suite["tasks"] if t["name"] == "paper_100v25"))
    data["params"] = {**data["params"], "sigma_a": 2.45}
    draw = Task(data, suite=suite["name"]).training_draws(4)[2]
    sc = draw.scenario.replace(mode="P2")
    att, dfd = draw.layout(torch.float64)
    x = np.load(Path(__file__).parent / "data" / "plan_all_defenders_lost.npy", allow_pickle=False)

    def objective(dtype):
        sim = Simulator(sc, batch_size=1, seed=0, dtype=dtype)
        state = sim.reset(attacker_pos=att.to(dtype), defender_pos=dfd.to(dtype))
        return TrajectoryObjective.from_state(sc, state, "P2", 7, dtype=dtype, w_attackers=None, w_defenders=0.0,
                                              objective="log_hazard", shared=False)

    old = native_step.use_native_step(True)
    try:
        loss, grad, info = objective(torch.float32).evaluate(x, grad=True)
        loss64, grad64, _ = objective(torch.float64).evaluate(x, grad=True)
    finally:
        native_step.use_native_step(old)
    assert info[0]["defenders_lost"] > 24.9 and info[0]["one_minus_q0"] > 0.999  # the regime of the failure
    assert np.isfinite(loss).all() and np.isfinite(grad).all()
    assert abs(float(loss[0]) - float(loss64[0])) <= 1e-4 * abs(float(loss64[0]))
    # float32 is ill-conditioned here (every defender dead, the HVU at 1e-8: the entries of the float32
    # gradient are 15-45 % of max|g| from float64's, the torch step's too): its direction holds
    cos = float((grad * grad64).sum() / np.sqrt((grad * grad).sum() * (grad64 * grad64).sum()))
    assert cos > 0.9, cos
