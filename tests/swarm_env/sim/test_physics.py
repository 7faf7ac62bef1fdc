"""Forces, damage kernel and saturation against MODEL.md (signs, sizes, cut-offs, clamping)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import erfc, ndtr

from swarm_env import load_scenario
from swarm_env.sim.kernels import evaluate
from swarm_env.sim.model import Params, damage_kernel, g_cohesion, g_repulsion, saturate

D64 = torch.float64


def _t(*v):
    return torch.tensor(v, dtype=D64)


def test_g_cohesion_sign_and_size():
    a, d0, d1, rmin = 0.5, 1.0, 6.0, 0.05
    r = _t(0.5, 1.0, 2.0, 5.999, 6.0, 10.0)
    g = g_cohesion(r, a, d0, d1, rmin)
    expected = [0.5 * (1 / 0.25 - 2), 0.0, 0.5 * (1 / 4 - 1 / 2), 0.5 * (1 / 5.999**2 - 1 / 5.999), 0.0, 0.0]
    np.testing.assert_allclose(g.numpy(), expected, rtol=1e-12, atol=1e-15)
    assert g[0] > 0  # repulsive below d0
    assert g[2] < 0 and g[3] < 0  # attractive between d0 and d1
    assert g[4] == 0 and g[5] == 0  # zero from d1 on


def test_g_repulsion_purely_repulsive_and_cut_off():
    r = torch.linspace(0.06, 2.999, 200, dtype=D64)
    g = g_repulsion(r, 6.0, 3.0, 0.05)
    assert (g > 0).all()
    assert torch.all(g[1:] < g[:-1])  # monotone: stronger when closer
    assert g_repulsion(_t(3.0, 3.5, 50.0), 6.0, 3.0, 0.05).abs().max() == 0
    assert g_repulsion(_t(1.0), 6.0, 3.0, 0.05).item() == pytest.approx(6.0 * (3.0 - 1.0))


def test_cohesion_potential_minimum_at_d0():
    # g = -dU/dr, so U(r) = -int g dr; its minimum on (r_min, d1) is where g changes sign: d0
    for d0 in (0.7, 1.0, 2.5):
        r = torch.linspace(0.2, 5.9, 20001, dtype=D64)
        g = g_cohesion(r, 0.5, d0, 6.0, 0.05)
        u = -torch.cumulative_trapezoid(g, r)
        r_star = r[1:][u.argmin()]
        assert r_star.item() == pytest.approx(d0, abs=1e-3)


def test_clamping_at_r_min():
    g_small = g_cohesion(_t(1e-9, 0.01, 0.05), 0.5, 1.0, 6.0, 0.05)
    assert torch.isfinite(g_small).all()
    assert torch.allclose(g_small, g_small[2].expand(3))
    gd = g_repulsion(_t(0.0, 0.05), 6.0, 3.0, 0.05)
    assert gd[0] == gd[1]


def test_damage_kernel_values_and_monotone():
    x = torch.linspace(0, 12, 500, dtype=D64)
    phi = damage_kernel(x)
    assert phi[0].item() == 1.0
    assert torch.all(phi[1:] <= phi[:-1]) and torch.all(phi[1:50] < phi[:49])
    np.testing.assert_allclose(phi.numpy(), erfc(x.numpy() / math.sqrt(2)), rtol=1e-12)
    # the MATLAB convention: normcdf(-x) is half of Phi
    np.testing.assert_allclose(phi.numpy(), 2 * ndtr(-x.numpy()), rtol=1e-10, atol=1e-300)


@given(st.lists(st.floats(-50, 50), min_size=3, max_size=3), st.floats(0.1, 20))
def test_saturate_bounds_norm_and_keeps_direction(v, a_max):
    a = torch.tensor([v], dtype=D64)
    out = saturate(a, a_max)
    n_in, n_out = a.norm().item(), out.norm().item()
    assert n_out <= a_max * (1 + 1e-12)
    if n_in <= a_max:
        assert torch.allclose(out, a)
    else:
        assert n_out == pytest.approx(a_max)
        assert torch.allclose(out / n_out, a / n_in)


# -- the batched evaluation: forces between concrete agents ---------------------------------------
def _params(**kw):
    base = dict(n_attackers=2, n_defenders=1, k_leader=0.0, lambda_a=0.0, lambda_d=0.0)
    return Params.from_scenario(load_scenario(None, **{**base, **kw}))


def _eval(p, x, s, h=(1000.0, 0.0, 0.0), c_att=None, c_def=None):
    x = torch.tensor([x], dtype=D64)
    s = torch.tensor([s], dtype=D64).reshape(1, -1, 3)
    h = torch.tensor([h], dtype=D64)
    n, m = x.shape[1], s.shape[1]
    ca = torch.ones(1, n, dtype=D64) if c_att is None else torch.tensor([c_att], dtype=D64)
    cd = torch.ones(1, m, dtype=D64) if c_def is None else torch.tensor([c_def], dtype=D64)
    return evaluate(p, x, s, h, ca, cd, ca, cd)


FAR = [[500.0, 500.0, 500.0]]


def test_pair_force_repels_below_d0_attracts_between_d0_and_d1():
    p = _params()
    for r, sign in ((0.5, +1), (2.0, -1), (7.0, 0)):
        f = _eval(p, [[0, 0, 0], [r, 0, 0]], FAR).force[0]
        expected = 0.5 * (1 / r**2 - 1 / r) if r < 6 else 0.0
        # attacker 0 at the origin: x_01 = -r e_x, so the force on it is -g e_x
        assert f[0, 0].item() == pytest.approx(-expected, abs=1e-12)
        assert f[1, 0].item() == pytest.approx(expected, abs=1e-12)  # Newton's third law
        assert np.sign(f[1, 0].item()) == sign


def test_coincident_attackers_stay_finite():
    p = _params()
    f = _eval(p, [[1, 1, 1], [1, 1, 1]], FAR).force
    assert torch.isfinite(f).all() and f.abs().max() == 0


def test_defender_repulsion_pushes_attacker_away_and_scales_with_weight():
    p = _params(n_attackers=1)
    f1 = _eval(p, [[0, 0, 0]], [[0, 2.0, 0]]).force[0, 0]
    assert f1[1].item() == pytest.approx(-6.0 * (3 / 4 - 1 / 2) / 1.0, rel=1e-12)  # away from the defender (-y)
    f_half = _eval(p, [[0, 0, 0]], [[0, 2.0, 0]], c_def=[0.3]).force[0, 0]
    assert torch.allclose(f_half, 0.3 * f1)
    assert _eval(p, [[0, 0, 0]], [[0, 3.0, 0]]).force.abs().max() == 0  # cut off at s0


def test_leader_pull_has_size_k_toward_hvu():
    p = _params(n_attackers=1, k_leader=5.0)
    f = _eval(p, [[3.0, 4.0, 0.0]], FAR, h=(0.0, 0.0, 0.0)).force[0, 0]
    assert torch.allclose(f, torch.tensor([-3.0, -4.0, 0.0], dtype=D64))


def test_attrition_log_factors_match_formula():
    p = _params(n_attackers=1, lambda_a=0.05, lambda_d=0.1)
    r2 = 1.7**2
    ev = _eval(p, [[0, 0, 0]], [[1.7, 0, 0]], h=(0, 2.0, 0), c_att=[0.8], c_def=[0.6])
    dt = p.dt
    assert ev.log_att.item() == pytest.approx(math.log(1 - 0.1 * erfc(r2 / 3 / math.sqrt(2)) * 0.6 * dt), rel=1e-12)
    assert ev.log_def.item() == pytest.approx(math.log(1 - 0.05 * erfc(r2 / 2 / math.sqrt(2)) * 0.8 * dt), rel=1e-12)
    assert ev.log_hvu.item() == pytest.approx(math.log(1 - 0.05 * erfc(4 / 2 / math.sqrt(2)) * 0.8 * dt), rel=1e-12)


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 12), st.integers(0, 5), st.integers(0, 2**31 - 1))
def test_batched_kernel_matches_reference_forces(n, m, seed):
    from swarm_env.sim.reference import attacker_force

    sc = load_scenario(None, n_attackers=n, n_defenders=m)
    g = np.random.default_rng(seed)
    x = g.uniform(-4, 4, (n, 3))
    s = g.uniform(-4, 4, (m, 3))
    h = g.uniform(-4, 4, 3)
    ca, cd = g.uniform(0, 1, n), g.uniform(0, 1, m)
    ref = attacker_force(sc, x, s, h, ca, cd)
    t = lambda a: torch.tensor(a, dtype=D64)[None]  # noqa: E731
    ev = evaluate(Params.from_scenario(sc), t(x), t(s).reshape(1, m, 3), t(h), t(ca), t(cd), t(ca), t(cd))
    np.testing.assert_allclose(ev.force[0].numpy(), ref, rtol=1e-9, atol=1e-9)


# -- the torch all-pairs kernel: hand-written backward, scratch buffers, chunks ------------------
# (the native C kernel replaces it where it builds: tests/swarm_env/test_native.py checks the two
# against each other; these tests run the torch kernel itself)
@pytest.fixture
def torch_kernel():
    from swarm_env.sim import kernels

    old = kernels.use_native_kernel(False)
    yield
    kernels.use_native_kernel(old)


def _kernel_args(n: int, m: int, b: int, dtype=D64, seed: int = 0):
    """A configuration with every regime: a pair inside r_min (clamped), pairs beyond the cut-offs
    and with capped damage kernels, weights in (0, 1)."""
    sc = load_scenario(None, n_attackers=n, n_defenders=m)
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, n, 3, generator=g, dtype=dtype) * 8 - 4
    x[:, 1] = x[:, 0] + 0.01  # |x_0 - x_1| < r_min
    s = torch.rand(b, m, 3, generator=g, dtype=dtype) * 16 - 8
    s[:, 0] = 40.0  # far beyond every cut-off: capped kernels
    h = torch.rand(b, 3, generator=g, dtype=dtype) * 8 - 4
    w = [torch.rand(b, k, generator=g, dtype=dtype) * 0.8 + 0.1 for k in (n, m, n, m)]
    return Params.from_scenario(sc), x, s, h, *w


def test_pair_kernel_gradcheck(torch_kernel):
    from swarm_env.sim.kernels import evaluate_all_pairs

    p, *args = _kernel_args(6, 3, 2)

    def f(*a):
        ev = evaluate_all_pairs(p, *a)
        return ev.force, ev.log_att, ev.log_def, ev.log_hvu

    assert torch.autograd.gradcheck(f, tuple(a.clone().requires_grad_(True) for a in args))


@pytest.mark.parametrize("dtype", [torch.float32, D64])
def test_pair_kernel_backward_equals_autograd_of_the_traced_kernel(dtype, torch_kernel):
    from swarm_env.sim.kernels import evaluate_all_pairs
    from swarm_env.sim.kernels.torch_pairs import forward_traced as _pair_forward_traced

    p, *args = _kernel_args(30, 8, 3, dtype)
    grads = []
    for fn in (lambda *a: evaluate_all_pairs(p, *a), lambda *a: _pair_forward_traced(p, *a)):
        xs = [a.clone().requires_grad_(True) for a in args]
        out = fn(*xs)
        out = (out.force, out.log_att, out.log_def, out.log_hvu) if hasattr(out, "force") else out
        g = torch.Generator().manual_seed(1)
        loss = sum((o * torch.randn(o.shape, generator=g, dtype=dtype)).sum() for o in out)
        grads.append(torch.autograd.grad(loss, xs))
    tol = 1e-11 if dtype == D64 else 2e-4
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=tol, atol=tol * float(b.abs().max())), float((a - b).abs().max())


def test_traced_kernel_matches_eager(torch_kernel):
    from swarm_env.sim.kernels import evaluate_all_pairs
    from swarm_env.sim.kernels.torch_pairs import forward_traced as _pair_forward_traced

    p, *args = _kernel_args(30, 8, 3)
    ref = evaluate_all_pairs(p, *args)
    for f, got in zip(("force", "log_att", "log_def", "log_hvu"), _pair_forward_traced(p, *args)):
        assert torch.allclose(got, getattr(ref, f), rtol=1e-12, atol=1e-13), f


def test_pair_kernel_scratch_never_aliases_results(torch_kernel):
    from swarm_env.sim import kernels

    for dtype in (torch.float32, D64):
        p, *a1 = _kernel_args(20, 5, 4, dtype, seed=1)
        _, *a2 = _kernel_args(20, 5, 4, dtype, seed=2)
        first = kernels.evaluate_all_pairs(p, *a1)
        kept = [t.clone() for t in (first.force, first.log_att, first.log_def, first.log_hvu)]
        kernels.evaluate_all_pairs(p, *a2)  # reuses the scratch buffers
        xs = [t.clone().requires_grad_(True) for t in a2]
        ev = kernels.evaluate_all_pairs(p, *xs)
        (ev.force.sum() + ev.log_hvu.sum()).backward()  # the backward's scratch too
        assert all(torch.equal(k, t) for k, t in zip(kept, (first.force, first.log_att, first.log_def, first.log_hvu)))
        kernels.release_scratch()
        again = kernels.evaluate_all_pairs(p, *a1)
        assert torch.equal(again.force, first.force) and torch.equal(again.log_hvu, first.log_hvu)


def test_chunked_kernel_equals_one_chunk(monkeypatch, torch_kernel):
    from swarm_env.sim import kernels
    from swarm_env.sim.kernels import torch_pairs

    p, *args = _kernel_args(12, 4, 7)
    whole = kernels.evaluate_all_pairs(p, *args)
    monkeypatch.setattr(torch_pairs, "chunk_size", lambda n, m: 3)
    parts = kernels.evaluate_all_pairs(p, *args)
    for f in ("force", "log_att", "log_def", "log_hvu"):
        assert torch.allclose(getattr(parts, f), getattr(whole, f), rtol=1e-13, atol=1e-14), f
