"""device="cuda": the same simulator code on a GPU, against the CPU (skipped without a GPU)."""

from __future__ import annotations

import pytest
import torch

from swarm_env import MODES, Simulator, load_scenario

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA GPU on this machine (torch.cuda.is_available() is False)")

D64 = torch.float64


def _scenario(mode, interaction):
    return load_scenario("paper_100v25", mode=mode, interaction=interaction, attacker_distance=12.0,
                         defender_radius=6.0, t_final=1.0, lambda_a=1.0, lambda_d=1.5)


@pytest.mark.parametrize("interaction", ["all_pairs", "neighbor"])
@pytest.mark.parametrize("mode", MODES)
def test_cuda_rollout_equals_cpu(mode, interaction):
    sc = _scenario(mode, interaction)
    cpu = Simulator(sc, 4, seed=2, dtype=D64).rollout(reset=True, record_positions=True)
    gpu = Simulator(sc, 4, seed=2, dtype=D64, device="cuda").rollout(reset=True, record_positions=True)
    assert gpu.final.attacker_pos.device.type == "cuda"
    assert torch.allclose(gpu.attacker_pos.cpu(), cpu.attacker_pos, rtol=1e-9, atol=1e-9)
    assert torch.allclose(gpu.attacker_q.cpu(), cpu.attacker_q, rtol=1e-9, atol=1e-12)
    assert torch.allclose(gpu.hvu_q.cpu(), cpu.hvu_q, rtol=1e-9, atol=1e-12)
    if mode == "P0":
        assert torch.equal(gpu.final.attacker_alive.cpu(), cpu.final.attacker_alive)


@pytest.mark.parametrize("interaction", ["all_pairs", "neighbor"])
def test_cuda_gradient_equals_cpu(interaction):
    sc = _scenario("P2", interaction)
    grads = []
    for dev in ("cpu", "cuda"):
        sim = Simulator(sc, 2, seed=1, dtype=D64, device=dev)
        sim.reset()
        traj = sim.state.defender_pos[None].expand(11, -1, -1, -1).clone().requires_grad_(True)
        h = sim.rollout(defender_pos=traj, n_steps=10)
        (-h.hvu_log_q[-1].sum() + h.attacker_q[-1].sum()).backward()
        grads.append(traj.grad.cpu())
    assert grads[0].abs().sum() > 0
    assert torch.allclose(grads[0], grads[1], rtol=1e-7, atol=1e-10)


def test_cuda_ten_thousand_attackers_float32():
    n = 10_000
    k = (n / 100) ** (1 / 3)
    sc = load_scenario("paper_100v25", n_attackers=n, n_defenders=n // 4, attacker_spread=10 * k,
                       attacker_distance=12 * k, defender_radius=8 * k)
    sim = Simulator(sc, 4, seed=0, device="cuda")
    assert sim.interaction == "neighbor"
    sim.reset()
    with torch.no_grad():
        h = sim.rollout(n_steps=5)
    assert torch.isfinite(h.final.attacker_pos).all()
