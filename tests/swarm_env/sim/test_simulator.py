"""The Simulator against MODEL.md: mode rules, invariants, closed forms, reference, seeding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import erfc

from swarm_env import MODES, Simulator, initial_layout, load_scenario
from swarm_env.sim import kernels, model, rng
from swarm_env.sim.kernels import torch_pairs
from swarm_env.sim.reference import RefState, reference_step

D64 = torch.float64


def _static(**kw):
    """Forces switched off: agents stay where they are; only attrition acts."""
    base = dict(alpha_cohesion=0.0, alpha_repulsion=0.0, k_leader=0.0)
    return load_scenario(None, **{**base, **kw})


def _phi(r2, sigma):
    return erfc(r2 / sigma / math.sqrt(2))


# -- invariants over random engagements (every mode) ----------------------------------------------
@settings(max_examples=12, deadline=None)
@given(mode=st.sampled_from(MODES), seed=st.integers(0, 2**32), lam=st.floats(0.2, 4.0))
def test_invariants_probabilities_monotone_and_dead_stay_dead(mode, seed, lam):
    # a close, dense engagement with high fire rates so that agents really die within 2 s
    sc = load_scenario("small_20v5", mode=mode, lambda_a=lam, lambda_d=lam, attacker_distance=4.0,
                       attacker_spread=6.0, defender_radius=3.0, t_final=2.0)
    sim = Simulator(sc, batch_size=3, seed=seed, dtype=D64)
    prev = sim.reset()
    for _ in range(sc.n_steps):
        cur = sim.step(torch.rand(3, 5, 3, generator=torch.Generator().manual_seed(seed % 1000), dtype=D64) * 2 - 1)
        for name in ("attacker", "defender", "hvu"):
            q, q0 = getattr(cur, f"{name}_q"), getattr(prev, f"{name}_q")
            alive, alive0 = getattr(cur, f"{name}_alive"), getattr(prev, f"{name}_alive")
            assert ((q >= 0) & (q <= 1)).all()
            assert (q <= q0 + 1e-15).all(), f"{name} Q increased"
            assert not (alive & ~alive0).any(), f"a dead {name} came back"
            if mode in ("P1", "P2"):
                assert alive.all()
            if mode == "P0":
                assert torch.equal(q, alive.to(q.dtype))
        if mode in ("P0", "P3"):  # dead agents do not move and have no velocity
            dead = ~prev.attacker_alive
            assert torch.equal(cur.attacker_pos[dead], prev.attacker_pos[dead])
            assert (cur.attacker_vel[~cur.attacker_alive] == 0).all()
            dead = ~prev.defender_alive
            assert torch.equal(cur.defender_pos[dead], prev.defender_pos[dead])
        if mode == "P3":  # dropped agents' Q freezes; the indicator is Q >= 0.5
            dropped = ~prev.attacker_alive
            assert torch.equal(cur.attacker_q[dropped], prev.attacker_q[dropped])
            assert torch.equal(cur.attacker_alive, cur.attacker_q >= 0.5)
            assert torch.equal(cur.defender_alive, cur.defender_q >= 0.5)
        prev = cur


# -- mode rules --------------------------------------------------------------------------------------
def _run_positions(sc, seed=3, steps=200):
    sim = Simulator(sc, batch_size=1, seed=seed, dtype=D64)
    sim.reset()
    return sim.rollout(n_steps=steps, record_positions=True)


def test_p1_motion_ignores_attrition_p2_does_not():
    kw = dict(attacker_distance=6.0, attacker_spread=6.0, defender_radius=4.0, t_final=10.0)
    hot = dict(lambda_a=5.0, lambda_d=5.0)
    cold = dict(lambda_a=0.0, lambda_d=0.0)
    p1_hot = _run_positions(load_scenario("small_20v5", mode="P1", **kw, **hot))
    p1_cold = _run_positions(load_scenario("small_20v5", mode="P1", **kw, **cold))
    assert p1_hot.attacker_q[-1].min() < 0.5  # attrition really happened
    assert torch.equal(p1_hot.attacker_pos, p1_cold.attacker_pos)
    p2_hot = _run_positions(load_scenario("small_20v5", mode="P2", **kw, **hot))
    assert (p2_hot.attacker_pos[-1] - p1_hot.attacker_pos[-1]).abs().max() > 1e-3


def test_p2_weights_forces_and_fire_by_q():
    sc = load_scenario(None, n_attackers=2, n_defenders=1, k_leader=0.0, mode="P2")
    p = model.Params.from_scenario(sc)
    sim = Simulator(sc, batch_size=1, dtype=D64)
    st0 = sim.reset(attacker_pos=[[0, 0, 0], [0.5, 0, 0]], defender_pos=[[0, 2.0, 0]], hvu_pos=[0, 0, 3.0])
    from dataclasses import replace

    st_half = replace(st0, attacker_q=torch.tensor([[1.0, 0.25]], dtype=D64), defender_q=torch.tensor([[0.4]], dtype=D64))
    e_full = sim._evaluate(st0)
    e_half = sim._evaluate(st_half)
    # force on attacker 0 = 0.25 * (cohesion from 1) + 0.4 * (repulsion from the defender)
    coh = kernels.evaluate(p, st0.attacker_pos, st0.defender_pos, st0.hvu_pos, torch.tensor([[1.0, 1.0]], dtype=D64),
                           torch.zeros(1, 1, dtype=D64), st0.attacker_q, st0.defender_q).force
    rep = e_full.force - coh
    assert torch.allclose(e_half.force[0, 0], 0.25 * coh[0, 0] + 0.4 * rep[0, 0])
    # fire: the defender's factor on attackers uses e = its Q
    assert e_half.log_att[0, 0].item() == pytest.approx(math.log1p(-0.1 * _phi(4.0, 3.0) * 0.4 * sc.dt))


def test_p3_drops_below_threshold_freezes_and_stops_interacting():
    # one defender next to an attacker swarm with a deadly fire rate: it drops below 0.5 quickly
    sc = _static(n_attackers=3, n_defenders=1, mode="P3", lambda_a=5.0, lambda_d=0.0, t_final=5.0)
    sim = Simulator(sc, batch_size=1, dtype=D64)
    sim.reset(attacker_pos=[[0, 0, 0], [0.3, 0, 0], [0, 0.3, 0]], defender_pos=[[0.1, 0.1, 0]],
              defender_vel=[[0.2, 0, 0]], hvu_pos=[50, 0, 0])
    qs, pos = [], []
    for _ in range(sc.n_steps):
        s = sim.step(torch.ones(1, 1, 3, dtype=D64))
        qs.append(s.defender_q[0, 0].item())
        pos.append(s.defender_pos[0, 0].clone())
    k = next(i for i, q in enumerate(qs) if q < 0.5)
    assert k < len(qs) - 10
    assert all(q == qs[k] for q in qs[k:])  # frozen
    assert all(torch.equal(p_, pos[k]) for p_ in pos[k:])  # stopped
    assert sim.state.defender_alive.sum() == 0 and (sim.state.defender_vel == 0).all()
    # and it no longer repels attackers: the evaluation's weights are zero
    ev = sim._evaluate(sim.state)
    assert ev.log_att.abs().max() == 0


def _markov_one_on_one(pa, pd, steps):
    """Exact P(attacker alive), P(defender alive) after ``steps`` of the P0 chain (static)."""
    # states: both alive, attacker only, defender only, none
    p = np.array([1.0, 0, 0, 0])
    t = np.array([
        [pa * pd, pa * (1 - pd), (1 - pa) * pd, (1 - pa) * (1 - pd)],
        [0, 1, 0, 0],  # a lone attacker is never fired at
        [0, 0, 1, 0],
        [0, 0, 0, 1],
    ])
    for _ in range(steps):
        p = p @ t
    return p[0] + p[1], p[0] + p[2]


def test_p0_removal_probability_matches_exact_markov_chain():
    sc = _static(n_attackers=1, n_defenders=1, mode="P0", lambda_a=0.6, lambda_d=0.9, t_final=3.0)
    r = 1.2
    b = 40000
    sim = Simulator(sc, batch_size=b, seed=11, dtype=D64)
    sim.reset(attacker_pos=[[0, 0, 0]], defender_pos=[[r, 0, 0]], hvu_pos=[100, 0, 0])
    final = sim.rollout().final
    pa = 1 - 0.9 * _phi(r * r, sc.sigma_d) * sc.dt  # attacker's factor while the defender lives
    pd = 1 - 0.6 * _phi(r * r, sc.sigma_a) * sc.dt
    exact_a, exact_d = _markov_one_on_one(pa, pd, sc.n_steps)
    for est, exact in ((final.attacker_alive.double().mean().item(), exact_a),
                       (final.defender_alive.double().mean().item(), exact_d)):
        se = math.sqrt(exact * (1 - exact) / b)
        assert abs(est - exact) < 4 * se, (est, exact, se)
    # the deterministic P1 value is the mean-field one and differs from the exact chain
    p1 = Simulator(sc.replace(mode="P1"), 1, dtype=D64)
    p1.reset(attacker_pos=[[0, 0, 0]], defender_pos=[[r, 0, 0]], hvu_pos=[100, 0, 0])
    assert abs(p1.rollout().final.attacker_q.item() - exact_a) > 0.005


def test_p0_hvu_survival_matches_product_when_attackers_cannot_die():
    sc = _static(n_attackers=4, n_defenders=0, mode="P0", lambda_a=0.4, t_final=2.0)
    att = [[0.5, 0, 0], [0, 1.0, 0], [0, 0, 1.5], [2.0, 0, 0]]
    b = 40000
    sim = Simulator(sc, batch_size=b, seed=5, dtype=D64)
    sim.reset(attacker_pos=att, hvu_pos=[0, 0, 0])
    est = sim.rollout().final.hvu_alive.double().mean().item()
    r2 = (np.array(att) ** 2).sum(1)
    exact = np.prod(1 - 0.4 * _phi(r2, sc.sigma_a) * sc.dt) ** sc.n_steps
    assert abs(est - exact) < 4 * math.sqrt(exact * (1 - exact) / b)
    # P1 with no attacker losses gives exactly that product
    p1 = Simulator(sc.replace(mode="P1"), 1, dtype=D64)
    p1.reset(attacker_pos=att, hvu_pos=[0, 0, 0])
    assert p1.rollout().final.hvu_q.item() == pytest.approx(exact, rel=1e-10)


@pytest.mark.parametrize("mode", ["P1", "P2"])
def test_deterministic_attrition_converges_to_continuous_limit(mode):
    # coincident pair, forces off: dQa/dt = -a Qa Qd, dQd/dt = -b Qa Qd (a = lambda_d, b = lambda_a).
    # Then dQa/dQd = a/b, so Qa = 1 + (a/b)(Qd - 1), and Qd solves the Bernoulli equation
    # Qd' = -Qd (c + a Qd), c = b - a:  Qd(t) = c / ((c + a) e^{ct} - a).
    a, b, t = 1.5, 0.8, 2.0
    c = b - a
    qd_exact = c / ((c + a) * math.exp(c * t) - a)
    qa_exact = 1 + (a / b) * (qd_exact - 1)
    errs = []
    for dt in (0.1, 0.05, 0.025, 0.0125):
        sc = _static(n_attackers=1, n_defenders=1, mode=mode, lambda_a=b, lambda_d=a, t_final=t, dt=dt)
        sim = Simulator(sc, 1, dtype=D64)
        sim.reset(attacker_pos=[[0, 0, 0]], defender_pos=[[0, 0, 0]], hvu_pos=[100, 0, 0])
        f = sim.rollout().final
        errs.append(max(abs(f.attacker_q.item() - qa_exact), abs(f.defender_q.item() - qd_exact)))
    assert errs[-1] < 5e-3
    ratios = [errs[i] / errs[i + 1] for i in range(len(errs) - 1)]
    assert all(1.7 < q < 2.3 for q in ratios), ratios  # first order in dt


# -- integrator --------------------------------------------------------------------------------------
def test_damping_alone_decays_velocity_as_the_verlet_factor():
    sc = _static(n_attackers=1, n_defenders=0, damping=2.0, t_final=3.0, lambda_a=0.0)
    sim = Simulator(sc, 1, dtype=D64)
    v0 = torch.tensor([[[1.0, -2.0, 0.5]]], dtype=D64)
    sim.reset(attacker_pos=[[0, 0, 0]], attacker_vel=v0[0], hvu_pos=[100, 0, 0])
    k = sc.n_steps
    v = sim.rollout().final.attacker_vel
    factor = (1 - 0.5 * sc.dt * sc.damping) ** 2
    assert torch.allclose(v, v0 * factor**k, rtol=1e-12)
    # the continuous limit v0 exp(-b t): the error of the decay exponent falls linearly with dt
    errs = []
    for dt in (0.05, 0.025, 0.0125):
        sim = Simulator(sc.replace(dt=dt), 1, dtype=D64)
        sim.reset(attacker_pos=[[0, 0, 0]], attacker_vel=v0[0], hvu_pos=[100, 0, 0])
        v = sim.rollout().final.attacker_vel
        errs.append(abs(math.log(v[0, 0, 0].item()) + sc.damping * sc.t_final))
    assert errs[-1] < 0.04
    assert 1.8 < errs[0] / errs[1] < 2.2 and 1.8 < errs[1] / errs[2] < 2.2


def test_lone_attacker_reaches_terminal_speed_k_over_b():
    sc = load_scenario(None, n_attackers=1, n_defenders=0, k_leader=3.0, damping=2.0, t_final=20.0)
    sim = Simulator(sc, 1, dtype=D64)
    sim.reset(attacker_pos=[[500.0, 0, 0]], hvu_pos=[0, 0, 0])
    v = sim.rollout().final.attacker_vel[0, 0]
    assert v.norm().item() == pytest.approx(3.0 / 2.0, rel=1e-6)
    assert v[0] < 0  # towards the HVU


def test_saturation_caps_attacker_acceleration():
    sc = _static(n_attackers=1, n_defenders=0, damping=100.0, attacker_max_accel=2.0, t_final=0.1, dt=0.05)
    sim = Simulator(sc, 1, dtype=D64)
    sim.reset(attacker_pos=[[0, 0, 0]], attacker_vel=[[1.0, 0, 0]], hvu_pos=[100, 0, 0])
    v1 = sim.step().attacker_vel[0, 0, 0].item()
    # two half kicks of size dt/2 * 2 (saturated), the second from v_half = 1 - 0.05
    assert v1 == pytest.approx(1.0 - 0.05 - 0.05)


def test_one_pairwise_evaluation_per_step(monkeypatch):
    calls = []
    orig = kernels.evaluate

    def counting(*a, **k):
        calls.append(1)
        return orig(*a, **k)

    monkeypatch.setattr(kernels, "evaluate", counting)  # the one entry point of the pair evaluation
    monkeypatch.setitem(kernels.native_step._ENABLED, "on", False)  # the torch step (the native one evaluates in C)
    sim = Simulator(load_scenario("small_20v5", t_final=1.0), 2, seed=0)
    sim.reset()
    assert len(calls) == 1
    sim.rollout()
    assert len(calls) == 1 + sim.n_steps


def test_a_rollout_on_the_native_step_is_one_native_call(monkeypatch):
    ns = kernels.native_step
    if not ns.available():
        pytest.skip(f"native step: {ns.status()}")
    calls = []
    orig = ns._forward

    def counting(*a, **k):
        calls.append(a[0].n)
        return orig(*a, **k)

    monkeypatch.setattr(ns, "_forward", counting)
    sim = Simulator(load_scenario("small_20v5", t_final=1.0), 2, seed=0, mode="P2")
    sim.reset()
    sim.rollout(defender_pos=sim.state.defender_pos[None].expand(sim.n_steps + 1, -1, -1, -1))
    assert calls == [sim.n_steps]  # every step in one call


def test_defender_double_integrator_and_box_clip():
    sc = _static(n_attackers=1, n_defenders=2, t_final=1.0, lambda_a=0.0, lambda_d=0.0)
    sim = Simulator(sc, 1, dtype=D64)
    sim.reset(attacker_pos=[[90, 0, 0]], defender_pos=[[0, 0, 0], [1, 1, 1]], defender_vel=[[0, 0, 0], [0.5, 0, 0]])
    u = torch.tensor([[[0.5, -3.0, 0.0], [0.0, 0.0, 0.2]]], dtype=D64)
    s = sim.step(u)
    uc = u.clamp(-1, 1)
    dt = sc.dt
    s0 = torch.tensor([[[0, 0, 0], [1, 1, 1]]], dtype=D64)
    w0 = torch.tensor([[[0, 0, 0], [0.5, 0, 0]]], dtype=D64)
    assert torch.allclose(s.defender_pos, s0 + dt * w0 + 0.5 * dt * dt * uc)
    assert torch.allclose(s.defender_vel, w0 + dt * uc)


def test_speed_cap_bounds_defender_speed():
    sc = _static(n_attackers=1, n_defenders=1, t_final=5.0, defender_max_speed=0.5)
    sim = Simulator(sc, 1, dtype=D64)
    sim.reset(attacker_pos=[[90, 0, 0]], defender_pos=[[0, 0, 0]])
    hist = sim.rollout(lambda s: torch.ones_like(s.defender_pos), record_positions=True)
    speeds = (hist.defender_pos[1:] - hist.defender_pos[:-1]).norm(dim=-1) / sc.dt
    assert speeds.max().item() <= 0.5 + 1e-12
    assert sim.state.defender_vel.norm().item() == pytest.approx(0.5)


# -- the fast simulator against the plain reference ---------------------------------------------------
def _to_ref(st, b):
    g = lambda t: t[b].detach().numpy().astype(float)  # noqa: E731
    return RefState(g(st.attacker_pos), g(st.attacker_vel), g(st.attacker_q), g(st.attacker_alive).astype(bool),
                    g(st.defender_pos), g(st.defender_vel), g(st.defender_q), g(st.defender_alive).astype(bool),
                    g(st.hvu_pos), float(st.hvu_q[b]), bool(st.hvu_alive[b]))


@pytest.mark.parametrize("mode", MODES)
def test_simulator_matches_numpy_reference(mode):
    sc = load_scenario("small_20v5", mode=mode, lambda_a=1.0, lambda_d=1.5, attacker_distance=5.0, attacker_spread=6.0,
                       defender_radius=3.0, t_final=1.5, defender_max_speed=2.0)
    b = 3
    sim = Simulator(sc, b, seed=7, dtype=D64)
    st_ = sim.reset()
    refs = [_to_ref(st_, i) for i in range(b)]
    gen = torch.Generator().manual_seed(0)
    for _ in range(sc.n_steps):
        u = torch.rand(b, 5, 3, generator=gen, dtype=D64) * 4 - 2
        omega = rng.uniform(sim._keys, sim._episode, rng.STREAM_P0, st_.step, 1 + 20 + 5, D64).numpy()
        st_ = sim.step(u)
        refs = [reference_step(sc, r, u[i].numpy(), omega[i]) for i, r in enumerate(refs)]
    for i, r in enumerate(refs):
        np.testing.assert_allclose(st_.attacker_pos[i].numpy(), r.x, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(st_.attacker_vel[i].numpy(), r.v, rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(st_.defender_pos[i].numpy(), r.s, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(st_.attacker_q[i].numpy(), r.qa, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(st_.defender_q[i].numpy(), r.qd, rtol=1e-9, atol=1e-12)
        assert st_.hvu_q[i].item() == pytest.approx(r.q0, rel=1e-9, abs=1e-12)
        assert st_.attacker_alive[i].numpy().tolist() == r.alive_a.tolist()
        assert st_.defender_alive[i].numpy().tolist() == r.alive_d.tolist()
    if mode != "P1":  # the test is only meaningful if attrition acted on motion
        assert (st_.attacker_q < 0.9).any()


def test_float32_tracks_float64_over_a_short_horizon():
    sc = load_scenario("paper_100v25", t_final=5.0)
    a = Simulator(sc, 2, seed=1, dtype=torch.float32).rollout(reset=True).final
    b = Simulator(sc, 2, seed=1, dtype=D64).rollout(reset=True).final
    assert (a.attacker_pos.double() - b.attacker_pos).abs().max() < 1e-3


# -- batching, seeding, determinism --------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
def test_batch_equals_single_runs(mode):
    sc = load_scenario("small_20v5", mode=mode, lambda_a=0.5, lambda_d=0.5, attacker_distance=8.0, t_final=4.0)
    seeds = [3, 17, 99, 2024]
    batch = Simulator(sc, 4, seed=seeds, dtype=D64)
    hb = batch.rollout(reset=True, seed=seeds)
    for i, s in enumerate(seeds):
        single = Simulator(sc, 1, seed=[s], dtype=D64)
        h1 = single.rollout(reset=True, seed=[s])
        torch.testing.assert_close(hb.final.attacker_pos[i], h1.final.attacker_pos[0], rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(hb.attacker_q[:, i], h1.attacker_q[:, 0], rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(hb.hvu_q[:, i], h1.hvu_q[:, 0], rtol=1e-10, atol=1e-12)
        assert torch.equal(hb.final.defender_alive[i], h1.final.defender_alive[0])


def test_large_batch_is_chunked_consistently():
    sc = load_scenario("paper_100v25", t_final=0.5)
    n_chunk = torch_pairs.chunk_size(100, 25)
    b = n_chunk * 2 + 3
    big = Simulator(sc, b, seed=4, dtype=D64).rollout(reset=True).final
    small = Simulator(sc, 3, seed=[int(x) for x in range(b - 3, b)], dtype=D64)
    del small
    # engagement b-1 of the chunked batch equals the same engagement run alone
    alone = Simulator(sc, 1, seed=4, dtype=D64)
    alone._keys[:] = rng.engagement_key(4, b - 1)
    alone_final = alone.rollout(reset=True).final
    torch.testing.assert_close(big.attacker_pos[b - 1], alone_final.attacker_pos[0], rtol=1e-10, atol=1e-10)


def test_seeded_p0_is_reproducible_and_seeds_differ():
    sc = load_scenario("small_20v5", mode="P0", lambda_a=1.0, lambda_d=1.0, attacker_distance=6, t_final=3.0)
    runs = [Simulator(sc, 16, seed=s).rollout(reset=True).final for s in (1, 1, 2)]
    assert torch.equal(runs[0].attacker_alive, runs[1].attacker_alive)
    assert torch.equal(runs[0].attacker_pos, runs[1].attacker_pos)
    assert not torch.equal(runs[0].attacker_alive, runs[2].attacker_alive)


def test_reset_without_seed_starts_a_new_episode_and_reseeding_repeats():
    sc = load_scenario("small_20v5")
    sim = Simulator(sc, 2, seed=5)
    a = sim.reset().attacker_pos.clone()
    b = sim.reset().attacker_pos.clone()
    c = sim.reset(seed=5).attacker_pos.clone()
    assert not torch.equal(a, b)
    assert torch.equal(a, c)


def test_seeding_leaves_global_generators_untouched(global_rngs_untouched):
    with global_rngs_untouched():  # the context manager asserts the three global states are unchanged
        sim = Simulator(load_scenario("small_20v5", mode="P0", t_final=1.0), 4, seed=9)
        hist = sim.rollout(reset=True)
        sim.reset(seed=3)
        Simulator(load_scenario("small_20v5"), 2)  # seed=None draws OS entropy, not the global RNG
    assert hist.hvu_q.shape[0] == sim.n_steps + 1  # a whole rollout (layouts and P0 draws) ran inside


def test_partial_reset_touches_only_the_given_engagements():
    sim = Simulator(load_scenario("small_20v5", t_final=2.0), 3, seed=0)
    sim.reset()
    sim.rollout(n_steps=10)
    before = sim.state
    after = sim.reset(env_ids=[1])
    assert torch.equal(after.attacker_pos[0], before.attacker_pos[0])
    assert torch.equal(after.attacker_pos[2], before.attacker_pos[2])
    assert after.step.tolist() == [10, 0, 10]
    assert not torch.equal(after.attacker_pos[1], before.attacker_pos[1])


def test_shared_layout_gives_identical_initial_state():
    sc = load_scenario("small_20v5")
    att, dfd = initial_layout(sc, seed=42)
    sim = Simulator(sc, 5, seed=0)
    st_ = sim.reset(attacker_pos=att, defender_pos=dfd)
    assert torch.equal(st_.attacker_pos, att.expand(5, -1, -1))
    # the default layout: attackers in a cube of side 10 centred 40 away, defenders on the radius-8 cap
    centre = torch.tensor([40.0, 0, 0])
    assert ((att - centre).abs() <= 5 + 1e-5).all()
    assert torch.allclose(dfd.norm(dim=-1), torch.full((5,), 8.0))
    assert (dfd[:, 0] / 8.0 >= math.cos(math.radians(60)) - 1e-6).all()


# -- differentiability ------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["P1", "P2", "P3"])
def test_rollout_is_differentiable_in_a_prescribed_trajectory(mode):
    sc = load_scenario("small_20v5", mode=mode, t_final=3.0, attacker_distance=6.0, defender_radius=3.0)
    sim = Simulator(sc, 1, seed=0, dtype=D64)
    s0 = sim.reset().defender_pos[0]
    traj = s0.expand(sc.n_steps + 1, -1, -1).clone().requires_grad_(True)
    hist = sim.rollout(defender_pos=traj)
    (-hist.hvu_log_q[-1].sum() + hist.attacker_q[-1].sum()).backward()
    assert torch.isfinite(traj.grad).all()
    assert traj.grad.abs().sum() > 0


# -- bad input ---------------------------------------------------------------------------------------------
def test_step_errors_are_clear_and_leave_state_untouched():
    sim = Simulator(load_scenario("small_20v5", t_final=0.1), 2, seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        sim.step(torch.zeros(2, 5, 3))
    st0 = sim.reset()
    bad = torch.zeros(2, 5, 3)
    bad[1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="defender 3 of engagement 1"):
        sim.step(bad)
    with pytest.raises(ValueError, match="shape"):
        sim.step(torch.zeros(2, 4, 3))
    assert sim.state is st0
    sim.step()
    sim.step()
    with pytest.raises(RuntimeError, match="t_final"):
        sim.step()
    with pytest.raises(ValueError, match="attacker_pos"):
        sim.reset(attacker_pos=torch.zeros(7, 3))


def test_rng_tensor_hash_matches_python_reference():
    x = torch.tensor([0, 1, 12345, 2**32 - 1, 2**31 + 7], dtype=torch.int64)
    assert rng.mix32(x).tolist() == [rng.mix32_int(int(v)) for v in x]
    u = rng.uniform(torch.tensor([1, 2]), torch.tensor([0, 0]), rng.STREAM_P0, 0, 100000)
    assert 0 <= u.min() and u.max() < 1
    assert abs(u.mean().item() - 0.5) < 0.003
    assert rng.engagement_key(0, 0) != rng.engagement_key(0, 1) != rng.engagement_key(1, 0)


def test_layout_set_is_the_defenders_of_one_seed_against_each_attacker_layout():
    from swarm_env import initial_layout, layout_set

    sc = load_scenario("small_20v5")
    att, dfd = layout_set(sc, 3, [5, 7, 5], runs=2)
    assert att.shape == (6, sc.n_attackers, 3) and dfd.shape == (sc.n_defenders, 3)
    assert torch.equal(dfd, initial_layout(sc, 3)[1])
    for i, s in enumerate([5, 5, 7, 7, 5, 5]):
        assert torch.equal(att[i], initial_layout(sc, s)[0])
    with pytest.raises(ValueError, match="at least one layout seed"):
        layout_set(sc, 0, [])
    with pytest.raises(ValueError, match="runs must be a positive int"):
        layout_set(sc, 0, [1], runs=0)
