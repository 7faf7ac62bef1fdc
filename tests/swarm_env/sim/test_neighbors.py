"""The neighbour-limited path against the all-pairs reference: pairs, evaluations, rollouts, gradients."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.special import erfc

from swarm_env import MODES, ScenarioError, Simulator, load_scenario
from swarm_env.sim.kernels import NEIGHBOR_MIN_AGENTS, evaluate, evaluate_all_pairs
from swarm_env.sim.kernels import neighbors as nb
from swarm_env.sim.model import Params, damage_cutoff_sq

D64 = torch.float64


def _config(n, m, b=2, spread=None, seed=0, dtype=D64, weights="random"):
    g = torch.Generator().manual_seed(seed)
    spread = 10.0 * (n / 100) ** (1 / 3) if spread is None else spread
    x = (torch.rand(b, n, 3, generator=g, dtype=dtype) - 0.5) * spread
    s = (torch.rand(b, m, 3, generator=g, dtype=dtype) - 0.5) * spread * 1.4  # some defenders outside the swarm
    h = torch.randn(b, 3, generator=g, dtype=dtype)
    if weights == "random":
        w = [torch.rand(b, k, generator=g, dtype=dtype) for k in (n, m, n, m)]
        w[0][:, ::5] = 0.0  # some dead / dropped agents
        w[3][:, ::3] = 0.0
    else:
        w = [torch.ones(b, k, dtype=dtype) for k in (n, m, n, m)]
    return x, s, h, w


def _params(**kw):
    return Params.from_scenario(load_scenario("paper_100v25", **kw))


def _bound(p, tol, n_enemies):
    lam = max(p.lambda_a, p.lambda_d)
    return n_enemies * lam * tol * p.dt / (1 - lam * p.dt) + 1e-12


def _maxabs(t):
    return t.abs().max().item() if t.numel() else 0.0


def _check_close(p, tol, ref, got, n, m):
    assert torch.allclose(got.force, ref.force, rtol=1e-9, atol=1e-9)
    assert torch.equal(got.log_hvu, ref.log_hvu) or torch.allclose(got.log_hvu, ref.log_hvu, rtol=1e-12, atol=1e-15)
    assert _maxabs(got.log_att - ref.log_att) <= _bound(p, tol, m)
    assert got.log_def.shape == ref.log_def.shape
    assert _maxabs(got.log_def - ref.log_def) <= _bound(p, tol, n)


# -- the cut-off ---------------------------------------------------------------------------------
@pytest.mark.parametrize("sigma", [0.5, 2.0, 3.0])
@pytest.mark.parametrize("tol", [1e-3, 1e-6, 1e-12])
def test_damage_cutoff_is_where_the_kernel_falls_to_the_tolerance(sigma, tol):
    rc2 = damage_cutoff_sq(sigma, tol)
    assert erfc(rc2 / sigma / math.sqrt(2)) == pytest.approx(tol, rel=1e-9)
    assert erfc(1.001 * rc2 / sigma / math.sqrt(2)) < tol
    with pytest.raises(ValueError):
        damage_cutoff_sq(sigma, 0.0)


def test_interaction_ranges():
    p = _params()
    r_aa, r_ad = nb.interaction_cutoffs(p, 1e-6)
    assert r_aa == pytest.approx(6.0)
    assert r_ad == pytest.approx(math.sqrt(damage_cutoff_sq(3.0, 1e-6)))  # sigma_d = 3 dominates s0 = 3
    assert nb.interaction_cutoffs(p, 1e-2)[1] == pytest.approx(3.0)  # then s0 does


# -- pair finding ------------------------------------------------------------------------------
@pytest.mark.parametrize("sub", [1, 2, 3])
@pytest.mark.parametrize("n,spread", [(1, 5.0), (2, 0.0), (60, 8.0), (300, 20.0)])
def test_attacker_pairs_equal_brute_force(sub, n, spread):
    x, _, _, _ = _config(n, 0, b=3, spread=spread, seed=n)
    order, i, j = nb.attacker_attacker_pairs(x, 4.0, sub)
    b = x.shape[0]
    got = {(min(a, c), max(a, c)) for a, c in zip(order[i].tolist(), order[j].tolist())}
    assert len(got) == len(i)  # each unordered pair once
    assert sorted(order.tolist()) == list(range(b * n))
    r2 = torch.cdist(x, x) ** 2
    want = set()
    for e in range(b):
        ii, jj = torch.nonzero(torch.triu(r2[e] < 16.0, diagonal=1), as_tuple=True)
        want |= {(e * n + a, e * n + c) for a, c in zip(ii.tolist(), jj.tolist())}
    assert got == want


@pytest.mark.parametrize("sub", [1, 2])
def test_cross_pairs_equal_brute_force(sub):
    x, s, _, _ = _config(200, 60, b=2, spread=15.0, seed=3)
    s = torch.cat([s, s.new_full((2, 1, 3), 1e4)], 1)  # one defender far outside the grid
    i, k = nb.cross_pairs(x, s, 3.5, sub)
    got = set(zip(i.tolist(), k.tolist()))
    assert len(got) == len(i)
    want = set()
    for e in range(2):
        ii, kk = torch.nonzero(torch.cdist(x[e], s[e]) < 3.5, as_tuple=True)
        want |= {(e * 200 + a, e * 61 + c) for a, c in zip(ii.tolist(), kk.tolist())}
    assert got == want


def test_pair_count_per_agent_is_constant_at_constant_density():
    # the linear-cost property, counted: pairs per attacker do not grow with N at constant density
    per = []
    for n in (500, 4000):
        x, _, _, _ = _config(n, 0, b=1, dtype=torch.float32)
        _, i, _ = nb.attacker_attacker_pairs(x, 6.0)
        per.append(len(i) / n)
    assert per[1] < 1.35 * per[0]  # only the boundary fraction shrinks


# -- evaluations ---------------------------------------------------------------------------------
@pytest.mark.parametrize("n,m,b", [(1, 0, 1), (1, 3, 2), (40, 10, 3), (250, 60, 2), (30, 0, 2)])
@pytest.mark.parametrize("tol", [1e-6, 1e-3])
def test_evaluation_agrees_with_all_pairs(n, m, b, tol):
    p = _params()
    x, s, h, w = _config(n, m, b, seed=n + m)
    ref = evaluate_all_pairs(p, x, s, h, *w)
    got = nb.evaluate_neighbors(p, x, s, h, *w, kernel_tolerance=tol)
    _check_close(p, tol, ref, got, n, m)
    via = evaluate(p, x, s, h, *w, interaction="neighbor", kernel_tolerance=tol)
    assert torch.equal(via.force, got.force)


def test_evaluation_with_clustered_and_coincident_agents():
    p = _params()
    x, s, h, w = _config(80, 20, 2, spread=1.0, seed=7)  # everybody within range of everybody
    x[:, 1] = x[:, 0]  # a coincident pair (distance clamped at r_min)
    s[:, 0] = x[:, 2]
    ref = evaluate_all_pairs(p, x, s, h, *w)
    got = nb.evaluate_neighbors(p, x, s, h, *w)
    assert torch.isfinite(got.force).all()
    _check_close(p, 1e-6, ref, got, 80, 20)


def test_error_bound_of_the_cut_off_holds_and_is_nearly_attained():
    # a loose tolerance makes the neglected rate visible; one defender just beyond r_c(sigma_d)
    tol = 1e-2
    p = _params(s0=1.0)  # so that the kernel cut-off, not s0, sets the attacker-defender range
    rc = math.sqrt(damage_cutoff_sq(3.0, tol))
    assert nb.interaction_cutoffs(p, tol)[1] == pytest.approx(rc)
    x = torch.zeros(1, 1, 3, dtype=D64)
    s = torch.tensor([[[rc * 1.0001, 0.0, 0.0]]], dtype=D64)
    h = torch.tensor([[50.0, 0.0, 0.0]], dtype=D64)
    w = [torch.ones(1, 1, dtype=D64)] * 4
    ref = evaluate_all_pairs(p, x, s, h, *w)
    got = nb.evaluate_neighbors(p, x, s, h, *w, kernel_tolerance=tol)
    err = (got.log_att - ref.log_att).abs().item()
    assert got.log_att.item() == 0.0  # neglected
    assert 0.99 * p.lambda_d * tol * p.dt < err <= _bound(p, tol, 1)


def test_verlet_lists_are_reused_and_rebuilt():
    p = _params()
    x, s, h, w = _config(200, 50, 2, seed=11)
    cache = nb.NeighborLists(skin=1.0)
    nb.evaluate_neighbors(p, x, s, h, *w, cache=cache)
    assert cache.builds == 1
    g = torch.Generator().manual_seed(1)
    x2 = x + 0.2 * (torch.rand(x.shape, generator=g, dtype=D64) - 0.5)  # moves < skin / 2
    got = nb.evaluate_neighbors(p, x2, s, h, *w, cache=cache)
    assert cache.builds == 1
    _check_close(p, 1e-6, evaluate_all_pairs(p, x2, s, h, *w), got, 200, 50)  # the list is still complete
    x3 = x2.clone()
    x3[0, 0] += 0.6  # one attacker moved more than skin / 2 from the build
    nb.evaluate_neighbors(p, x3, s, h, *w, cache=cache)
    assert cache.builds == 2
    nb.evaluate_neighbors(p, x3[:1], s[:1], h[:1], *(v[:1] for v in w), cache=cache)  # another batch
    assert cache.builds == 3


# -- gradients -----------------------------------------------------------------------------------
def test_gradients_agree_with_all_pairs():
    p = _params()
    x, s, h, w = _config(120, 30, 2, seed=5)

    def grads(fn, **kw):
        xs = [x.clone().requires_grad_(True), s.clone().requires_grad_(True)] + [v.clone().requires_grad_(True) for v in w]
        ev = fn(p, xs[0], xs[1], h, *xs[2:], **kw)
        loss = (ev.force * torch.linspace(-1, 1, 3, dtype=D64)).sum() + ev.log_att.sum() + 2 * ev.log_def.sum() + ev.log_hvu.sum()
        return torch.autograd.grad(loss, xs)

    # a tight kernel tolerance, so that the neglected pairs do not show in the comparison
    for a, b in zip(grads(evaluate_all_pairs), grads(nb.evaluate_neighbors, kernel_tolerance=1e-14)):
        assert torch.allclose(a, b, rtol=1e-7, atol=1e-9)


def test_gradcheck_of_the_neighbour_path():
    p = _params(r_min=0.3)
    x, s, h, w = _config(12, 4, 1, spread=4.0, seed=2)
    s = s * 0.5

    def f(x, s, c):
        ev = nb.evaluate_neighbors(p, x, s, h, c, w[1], c, w[3])
        return ev.force, ev.log_att, ev.log_def, ev.log_hvu

    assert torch.autograd.gradcheck(f, (x.requires_grad_(True), s.requires_grad_(True), w[0].requires_grad_(True)))


# -- the simulator ---------------------------------------------------------------------------------
def _sims(mode, **kw):
    sc = load_scenario("paper_100v25", mode=mode, attacker_distance=12.0, defender_radius=6.0, t_final=1.0,
                       lambda_a=1.0, lambda_d=1.5, **kw)
    return (Simulator(sc.replace(interaction="all_pairs"), 3, seed=4, dtype=D64),
            Simulator(sc.replace(interaction="neighbor"), 3, seed=4, dtype=D64))


@pytest.mark.parametrize("mode", MODES)
def test_rollouts_agree_in_every_mode(mode):
    ref, nbr = _sims(mode)
    assert (ref.interaction, nbr.interaction) == ("all_pairs", "neighbor")
    g = torch.Generator().manual_seed(0)
    u = torch.rand(ref.n_steps, 3, 25, 3, generator=g, dtype=D64) * 2 - 1
    a, b = ref.reset(), nbr.reset()
    for k in range(ref.n_steps):
        a, b = ref.step(u[k]), nbr.step(u[k])
    assert torch.allclose(a.attacker_pos, b.attacker_pos, rtol=1e-8, atol=1e-8)
    assert torch.allclose(a.defender_pos, b.defender_pos, rtol=1e-8, atol=1e-8)
    t = ref.n_steps
    assert (a.attacker_q - b.attacker_q).abs().max() <= t * _bound(ref.params, 1e-6, 25) + 1e-8
    assert (a.defender_q - b.defender_q).abs().max() <= t * _bound(ref.params, 1e-6, 100) + 1e-8
    assert torch.allclose(a.hvu_q, b.hvu_q, rtol=1e-8, atol=1e-10)
    assert torch.equal(a.attacker_alive, b.attacker_alive) and torch.equal(a.defender_alive, b.defender_alive)
    assert nbr._neighbors.builds < nbr._neighbors.evaluations  # the Verlet lists were reused


def test_gradient_flows_through_a_neighbour_rollout():
    ref, nbr = _sims("P2")
    grads = []
    for sim in (ref, nbr):
        sim.reset()
        traj = sim.state.defender_pos[None].expand(11, -1, -1, -1).clone().requires_grad_(True)
        h = sim.rollout(defender_pos=traj, n_steps=10)
        (-h.hvu_log_q[-1].sum() + h.attacker_q[-1].sum()).backward()
        grads.append(traj.grad)
    assert grads[1].abs().sum() > 0
    assert torch.allclose(grads[0], grads[1], rtol=1e-6, atol=1e-9)


def test_auto_selection_and_scenario_fields():
    assert Simulator("small_20v5").interaction == "all_pairs"
    assert Simulator("paper_100v25").interaction == "all_pairs"  # existing scenarios keep the reference
    from swarm_env.sim.kernels import NEIGHBOR_MIN_AGENTS_NATIVE, native_kernel_active

    # from the minimum size of the kernel that runs (the native one where it builds), auto decides per
    # configuration by the estimated work: a sparse large swarm takes the lists, a dense one all pairs
    n_big = 4 * (NEIGHBOR_MIN_AGENTS_NATIVE if native_kernel_active() else NEIGHBOR_MIN_AGENTS)
    k = (n_big / 100) ** (1 / 3)
    sparse = load_scenario("paper_100v25", n_attackers=n_big, n_defenders=0, attacker_spread=10 * k)
    big = Simulator(sparse)
    assert big.interaction == "auto"
    big.reset()
    assert big.interaction_path() == "neighbor"
    dense = Simulator(sparse.replace(attacker_spread=10.0))
    dense.reset()
    assert dense.interaction_path() == "all_pairs"  # every attacker within range of most others
    if native_kernel_active():
        mid = load_scenario("paper_100v25", n_attackers=NEIGHBOR_MIN_AGENTS, n_defenders=0)
        assert Simulator(mid).interaction == "all_pairs"
        assert Simulator(mid, dtype=torch.float64).interaction == "all_pairs"
    assert Simulator(sparse.replace(interaction="all_pairs")).interaction == "all_pairs"
    assert Simulator(load_scenario("small_20v5", interaction="neighbor")).interaction == "neighbor"
    for bad in (dict(interaction="grid"), dict(kernel_tolerance=0.0), dict(kernel_tolerance=0.5),
                dict(neighbor_skin=-1.0), dict(kernel_tolerance="tiny")):
        with pytest.raises(ScenarioError):
            load_scenario("small_20v5", **bad)
    assert load_scenario("small_20v5", kernel_tolerance="1e-9").kernel_tolerance == 1e-9


def test_skin_zero_rebuilds_every_step_and_agrees():
    sc = load_scenario("small_20v5", interaction="neighbor", attacker_distance=10.0, t_final=0.5)
    a = Simulator(sc, 2, seed=1, dtype=D64)
    b = Simulator(sc.replace(neighbor_skin=0.0), 2, seed=1, dtype=D64)
    ha, hb = a.rollout(reset=True, record_positions=True), b.rollout(reset=True, record_positions=True)
    assert b._neighbors.builds == b._neighbors.evaluations
    assert a._neighbors.builds < a._neighbors.evaluations
    # the lists with a skin also hold a few pairs beyond the kernel cut-off (computed exactly)
    assert torch.allclose(ha.attacker_pos, hb.attacker_pos, rtol=1e-9, atol=1e-9)
    assert (ha.defender_q - hb.defender_q).abs().max() <= 10 * _bound(a.params, 1e-6, 20)


def test_thousands_of_agents_step_in_float32():
    n = 3000
    k = (n / 100) ** (1 / 3)
    sc = load_scenario("paper_100v25", n_attackers=n, n_defenders=n // 4, attacker_spread=10 * k,
                       attacker_distance=12 * k, defender_radius=8 * k, interaction="neighbor")
    sim = Simulator(sc, 1, seed=0)  # (auto would keep all pairs here with the native kernel)
    assert sim.interaction == "neighbor"
    sim.reset()
    with torch.no_grad():
        h = sim.rollout(n_steps=3)
    assert torch.isfinite(h.final.attacker_pos).all() and torch.isfinite(h.final.attacker_q).all()


@pytest.mark.slow
def test_ten_thousand_attackers_and_2500_defenders_step_in_float32():
    n = 10_000
    k = (n / 100) ** (1 / 3)
    sc = load_scenario("paper_100v25", n_attackers=n, n_defenders=n // 4, attacker_spread=10 * k,
                       attacker_distance=40 * k, defender_radius=8 * k)
    sim = Simulator(sc, 1, seed=0)
    sim.reset()
    with torch.no_grad():
        h = sim.rollout(n_steps=5)
    assert torch.isfinite(h.final.attacker_pos).all()


def test_chunked_neighbour_batches_equal_one_chunk(monkeypatch):
    """Large batches are evaluated in engagement chunks (each with its own Verlet cache)."""
    from swarm_env import Simulator, load_scenario
    from swarm_env.sim import kernels

    sc = load_scenario("small_20v5", interaction="neighbor", attacker_distance=6.0, defender_radius=3.0,
                       lambda_a=0.5, lambda_d=0.5, t_final=2.0)
    whole = Simulator(sc, 6, seed=3, dtype=torch.float64).rollout(reset=True).final
    monkeypatch.setattr(kernels, "NEIGHBOR_CHUNK_AGENTS", 50)  # 2 engagements of 25 agents per chunk
    sim = Simulator(sc, 6, seed=3, dtype=torch.float64)
    chunked = sim.rollout(reset=True).final
    assert len(sim._neighbors._subs) == 3
    torch.testing.assert_close(chunked.attacker_pos, whole.attacker_pos, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(chunked.attacker_q, whole.attacker_q, rtol=1e-10, atol=1e-12)


def test_auto_break_even_follows_the_pair_kernel():
    from swarm_env.sim import kernels
    from swarm_env.sim.kernels import NEIGHBOR_MIN_AGENTS_NATIVE, resolve_interaction

    cpu32 = torch.empty(0)
    n = NEIGHBOR_MIN_AGENTS
    assert resolve_interaction("auto", n) == "auto"  # no tensor: the torch kernel's minimum
    want = "all_pairs" if kernels.native_kernel_active(cpu32) else "auto"
    assert resolve_interaction("auto", n, cpu32) == want
    assert resolve_interaction("auto", NEIGHBOR_MIN_AGENTS_NATIVE, cpu32) == "auto"
    old = kernels.use_native_kernel(False)
    try:
        assert resolve_interaction("auto", n, cpu32) == "auto"
    finally:
        kernels.use_native_kernel(old)
    assert resolve_interaction("all_pairs", 10**6, cpu32) == "all_pairs"
