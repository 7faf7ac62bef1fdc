"""Batched observation builders against a slow, obvious reference."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from swarm_env import Simulator, load_scenario
from swarm_env.envs.observations import ENTITY_FEATURES, ObservationSpec, defender_observations, global_state


def _state(mode="P2", b=3, steps=0, seed=0, **kw):
    sim = Simulator(load_scenario("small_20v5", mode=mode, **kw), batch_size=b, seed=seed, dtype=torch.float64)
    st = sim.reset()
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        st = sim.step(torch.rand(b, 5, 3, generator=g, dtype=torch.float64) * 2 - 1)
    return sim, st


def _reference(st, spec: ObservationSpec, b: int) -> np.ndarray:
    """One engagement, loops and sorting in numpy."""
    ap, av = st.attacker_pos[b].numpy(), st.attacker_vel[b].numpy()
    aq, aa = st.attacker_q[b].numpy(), st.attacker_alive[b].numpy()
    dp, dv = st.defender_pos[b].numpy(), st.defender_vel[b].numpy()
    dq, da = st.defender_q[b].numpy(), st.defender_alive[b].numpy()
    h = st.hvu_pos[b].numpy()
    c, L, V = spec.clip, spec.pos_scale, spec.vel_scale
    rows = []
    for k in range(len(dp)):
        own = [*np.clip((dp[k] - h) / L, -c, c), *np.clip(dv[k] / V, -c, c), dq[k], float(st.hvu_q[b]),
               max(0.0, (spec.t_final - float(st.t[b])) / spec.t_final)]
        blocks = []
        for pos, vel, q, alive, kk, skip in ((ap, av, aq, aa, spec.k_attackers, None), (dp, dv, dq, da, spec.k_defenders, k)):
            cand = [j for j in range(len(pos)) if alive[j] and j != skip]
            cand.sort(key=lambda j: float(((pos[j] - dp[k]) ** 2).sum()))
            feats = []
            for j in cand[:kk]:
                feats += [*np.clip((pos[j] - dp[k]) / L, -c, c), *np.clip((vel[j] - dv[k]) / V, -c, c), q[j], 1.0]
            feats += [0.0] * (ENTITY_FEATURES * kk - len(feats))
            blocks += feats
        rows.append(own + blocks)
    return np.array(rows)


@pytest.mark.parametrize("mode,steps", [("P2", 0), ("P2", 30), ("P0", 30), ("P3", 30)])
def test_matches_reference(mode, steps):
    sim, st = _state(mode, steps=steps)
    spec = ObservationSpec.from_scenario(sim.scenario, k_attackers=6, k_defenders=3)
    obs = defender_observations(st, spec).numpy()
    assert obs.shape == (3, 5, spec.obs_dim)
    for b in range(3):
        np.testing.assert_allclose(obs[b], _reference(st, spec, b), atol=1e-12)


def test_dead_entities_excluded_and_padding():
    sim, st = _state("P0", b=2)
    alive = st.attacker_alive.clone()
    alive[0, :17] = False  # 3 attackers live in engagement 0
    dalive = st.defender_alive.clone()
    dalive[0, 1:] = False
    st = replace(st, attacker_alive=alive, attacker_q=alive.double(), defender_alive=dalive, defender_q=dalive.double())
    spec = ObservationSpec.from_scenario(sim.scenario, k_attackers=8, k_defenders=4)
    obs = defender_observations(st, spec).numpy()
    sl = spec.obs_slices()
    att = obs[0, 0, sl["attackers"]].reshape(8, ENTITY_FEATURES)
    assert att[:3, 7].tolist() == [1, 1, 1] and not att[3:].any()
    assert not obs[0, 0, sl["defenders"]].any()  # every other defender is dead
    # k larger than the population: padded, still the fixed size
    spec_big = ObservationSpec.from_scenario(sim.scenario, k_attackers=30, k_defenders=10)
    big = defender_observations(st, spec_big)
    assert big.shape == (2, 5, spec_big.obs_dim)
    np.testing.assert_allclose(big[1].numpy(), _reference(st, spec_big, 1), atol=1e-12)


def test_nearest_first_and_self_excluded():
    sim, st = _state("P2", steps=5)
    spec = ObservationSpec.from_scenario(sim.scenario)
    obs = defender_observations(st, spec).numpy()
    sl = spec.obs_slices()
    for blk, k in (("attackers", spec.k_attackers), ("defenders", spec.k_defenders)):
        e = obs[..., sl[blk]].reshape(3, 5, k, ENTITY_FEATURES)
        d = (e[..., :3] ** 2).sum(-1)
        assert (np.diff(d, axis=-1) >= -1e-12).all()
        assert (d > 0).all()  # never itself (distance 0)


def test_batch_equals_single_and_space():
    sim, st = _state("P0", b=4, steps=20, seed=7)
    spec = ObservationSpec.from_scenario(sim.scenario)
    full = defender_observations(st, spec)
    for b in range(4):
        torch.testing.assert_close(defender_observations(st.index(b), spec), full[b : b + 1], rtol=0, atol=0)
    space = spec.observation_space()
    for row in full.float().reshape(-1, spec.obs_dim).numpy():
        assert space.contains(row)


def test_global_state_layout():
    sim, st = _state("P2", b=2, steps=3)
    spec = ObservationSpec.from_scenario(sim.scenario)
    g = global_state(st, spec).numpy()
    assert g.shape == (2, spec.state_dim)
    assert g[0, 0] == pytest.approx(float(st.hvu_q[0]))
    a0 = g[0, 2 : 2 + ENTITY_FEATURES]
    np.testing.assert_allclose(a0[:3], (st.attacker_pos[0, 0] - st.hvu_pos[0]).numpy() / spec.pos_scale)
    d0 = g[0, 2 + ENTITY_FEATURES * 20 : 2 + ENTITY_FEATURES * 21]
    np.testing.assert_allclose(d0[3:6], st.defender_vel[0, 0].numpy() / spec.vel_scale)
    assert spec.state_space().contains(g[0].astype(np.float32))


def test_far_away_is_clipped_into_the_space():
    sim, st = _state("P2", b=1)
    st = replace(st, defender_pos=st.defender_pos + 1e4, defender_vel=st.defender_vel - 1e3)
    spec = ObservationSpec.from_scenario(sim.scenario)
    obs = defender_observations(st, spec).float().numpy()[0]
    assert all(spec.observation_space().contains(o) for o in obs)
    assert obs[:, :3].max() == spec.clip


def test_spec_validation():
    with pytest.raises(ValueError, match="k_attackers"):
        ObservationSpec(20, 5, k_attackers=-1)
    with pytest.raises(ValueError, match="pos_scale"):
        ObservationSpec(20, 5, pos_scale=0.0)
