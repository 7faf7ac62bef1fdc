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


@pytest.mark.parametrize("layout", ["shared", "centralised"])
def test_cuda_vec_env_equals_cpu_across_auto_resets(layout):
    """The VecEnv on the GPU: same observations, rewards and dones as on the CPU, through deaths and resets."""
    import numpy as np

    from swarm_env.envs.vec_env import HVUDefenseVecEnv

    kw = dict(mode="P0", action_repeat=3, attacker_distance=4.0, attacker_spread=6.0, defender_radius=3.0,
              lambda_a=1.0, lambda_d=1.0, t_final=3.0, dtype=D64)
    runs = []
    for dev in ("cpu", "cuda"):
        venv = HVUDefenseVecEnv(4, layout=layout, device=dev, **kw)
        venv.seed(3)
        rows = [venv.reset()]
        rng = np.random.default_rng(0)
        for _ in range(25):  # past t_final: every engagement auto-resets at least once
            rows.append(venv.step(rng.uniform(-1, 1, (venv.num_envs, *venv.action_space.shape)).astype(np.float32))[:3])
        runs.append(rows)
    cpu, gpu = runs
    np.testing.assert_allclose(gpu[0], cpu[0], rtol=1e-9, atol=1e-9)
    for (o_c, r_c, d_c), (o_g, r_g, d_g) in zip(cpu[1:], gpu[1:], strict=True):
        np.testing.assert_array_equal(d_g, d_c)
        np.testing.assert_allclose(r_g, r_c, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(o_g, o_c, rtol=1e-9, atol=1e-9)
