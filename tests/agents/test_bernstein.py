"""Bernstein basis against scipy's BPoly, its properties, and trajectories under the bound."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.interpolate import BPoly

from agents.bernstein import BernsteinTrajectory, basis, basis_derivative, difference_matrix, elevate, rest_to_rest
from agents.optimizer import TrajectoryProjection, fit_move, heuristic_guesses
from swarm_env import initial_layout, load_scenario

T_F = 60.0


@pytest.mark.parametrize("n", [1, 2, 5, 15, 22, 30])
@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_basis_and_derivatives_match_bpoly(n: int, k: int) -> None:
    rng = np.random.default_rng(n * 10 + k)
    c = rng.normal(size=(n + 1, 3)) * 10
    t = np.linspace(0.0, T_F, 301)
    bp = BPoly(c[:, None, :], [0.0, T_F])
    ref = bp.derivative(k)(t) if k else bp(t)
    got = basis_derivative(n, t / T_F, k, T_F) @ c
    scale = max(1.0, float(np.abs(ref).max()))
    assert np.allclose(got, ref, rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("n", [0, 1, 7, 15, 30])
def test_partition_of_unity_and_nonnegative(n: int) -> None:
    b = basis(n, np.linspace(0, 1, 1001))
    assert np.all(b >= 0)
    assert np.allclose(b.sum(1), 1.0, atol=1e-13)


def test_endpoints() -> None:
    rng = np.random.default_rng(0)
    c = torch.as_tensor(rng.normal(size=(4, 16, 3)))
    tr = BernsteinTrajectory(c, T_F)
    p = tr.evaluate([0.0, T_F])
    assert torch.allclose(p[0], c[:, 0]) and torch.allclose(p[1], c[:, -1])
    v = tr.evaluate([0.0, T_F], k=1)
    n = tr.order
    assert torch.allclose(v[0], n / T_F * (c[:, 1] - c[:, 0]))
    assert torch.allclose(v[1], n / T_F * (c[:, -1] - c[:, -2]))
    assert torch.allclose(tr.initial_velocity, v[0])


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 30), seed=st.integers(0, 10_000))
def test_convex_hull(n: int, seed: int) -> None:
    c = np.random.default_rng(seed).uniform(-5, 5, size=(n + 1, 3))
    p = basis(n, np.linspace(0, 1, 257)) @ c
    assert np.all(p >= c.min(0) - 1e-12) and np.all(p <= c.max(0) + 1e-12)
    # the acceleration lies in the hull of the acceleration control points (the bound used)
    if n >= 2:
        a_cp = difference_matrix(n, 2, T_F) @ c
        a = basis_derivative(n, np.linspace(0, 1, 257), 2, T_F) @ c
        assert np.all(np.abs(a) <= np.abs(a_cp).max(0) + 1e-12)


@pytest.mark.parametrize("times", [1, 3])
def test_degree_elevation_keeps_the_curve(times: int) -> None:
    c = np.random.default_rng(1).normal(size=(2, 9, 3))
    e = elevate(c, times, axis=1)
    assert e.shape == (2, 9 + times, 3)
    t = np.linspace(0, 1, 101)
    assert np.allclose(np.einsum("tj,mjc->tmc", basis(8, t), c), np.einsum("tj,mjc->tmc", basis(8 + times, t), e))
    tr = BernsteinTrajectory(torch.as_tensor(c), T_F).elevate(times)
    assert torch.allclose(tr.evaluate(t * T_F), torch.as_tensor(np.einsum("tj,mjc->tmc", basis(8, t), c)))


def test_rest_to_rest_starts_and_ends_at_rest() -> None:
    a, b = np.zeros((1, 3)), np.array([[10.0, -3.0, 2.0]])
    c = rest_to_rest(a, b, 15, arrive=8)
    tr = BernsteinTrajectory(torch.as_tensor(c), T_F)
    v = tr.evaluate([0.0, T_F], k=1)
    assert torch.allclose(v, torch.zeros_like(v), atol=1e-12)
    assert np.allclose(c[0, -1], b[0]) and np.allclose(c[0, 0], a[0])


def _grid_accel(tr: BernsteinTrajectory, dt: float = 0.01) -> np.ndarray:
    n = round(tr.t_final / dt)
    return tr.on_grid(dt, n, k=2).numpy()


def test_heuristic_guesses_honour_initial_conditions_and_bound() -> None:
    sc = load_scenario("paper_100v25")
    _, dfd = initial_layout(sc, 3, dtype=torch.float64)
    for name, c in heuristic_guesses(sc, dfd.numpy(), 15):
        tr = BernsteinTrajectory(torch.as_tensor(c), sc.t_final)
        assert torch.allclose(tr.initial_position, dfd), name
        assert torch.allclose(tr.initial_velocity, torch.zeros_like(dfd)), name
        assert tr.max_abs_accel_cp() <= sc.defender_max_accel, name
        assert np.abs(_grid_accel(tr)).max() <= sc.defender_max_accel, name
    # a move too long for the bound is shortened, not left infeasible
    c = fit_move(np.zeros((1, 3)), np.array([[500.0, 0, 0]]), 15, T_F, 1.0, arrive=5)
    assert BernsteinTrajectory(torch.as_tensor(c), T_F).max_abs_accel_cp() <= 1.0


@pytest.mark.parametrize("v_max", [None, 0.8])
def test_projection_gives_feasible_trajectories_on_a_fine_grid(v_max: float | None) -> None:
    rng = np.random.default_rng(2)
    n, m, u_max = 12, 3, 0.5
    c0 = rng.normal(size=(m, 3)) * 5
    fixed = np.stack([c0, c0], 1)
    proj = TrajectoryProjection(n, T_F, u_max, v_max, fixed)
    y = c0[:, None] + rng.normal(size=(m, n - 1, 3)) * 30
    assert proj.violation(y) > 0
    x = proj(y)
    assert proj.violation(x) <= 1e-9
    tr = BernsteinTrajectory(torch.as_tensor(np.concatenate([fixed, x], 1)), T_F)
    assert torch.allclose(tr.initial_position, torch.as_tensor(c0))
    assert torch.allclose(tr.initial_velocity, torch.zeros(m, 3, dtype=torch.float64), atol=1e-12)
    acc = _grid_accel(tr)
    assert np.abs(acc).max() <= u_max + 1e-9
    if v_max is not None:
        vel = tr.on_grid(0.01, 6000, k=1).numpy()
        assert np.linalg.norm(vel, axis=-1).max() <= v_max + 1e-9
    # a projection is idempotent and leaves feasible points alone
    assert np.allclose(proj(x), x, atol=1e-9)
    # and it is the nearest feasible point: no random feasible point is closer
    for _ in range(20):
        z = proj(x + rng.normal(size=x.shape))
        assert np.sum((z - y) ** 2) >= np.sum((x - y) ** 2) - 1e-6


def test_save_load_roundtrip(tmp_path) -> None:
    c = torch.as_tensor(np.random.default_rng(4).normal(size=(3, 8, 3)))
    tr = BernsteinTrajectory(c, 12.5, {"scenario": "small_20v5", "layout_seed": 7})
    tr.save(tmp_path / "t.npz")
    back = BernsteinTrajectory.load(tmp_path / "t.npz")
    assert torch.equal(back.control_points, c) and back.t_final == 12.5 and back.meta["layout_seed"] == 7


def test_batched_projection_equals_bvls_on_random_polytopes() -> None:
    from scipy.optimize import lsq_linear

    rng = np.random.default_rng(5)
    n, u_max = 15, 1.0
    fixed = np.stack([rng.normal(size=(7, 4, 3)) * 5] * 2, axis=2)  # (7, 4, 2, 3): 7 plans x 4 defenders
    fixed[..., 1, :] += rng.normal(size=(7, 4, 3)) * 0.5  # non-zero initial velocities
    proj = TrajectoryProjection(n, 37.0, u_max, None, fixed)
    y = fixed[..., 1:2, :] + rng.normal(size=(7, 4, n - 1, 3)) * 20
    x = proj(y)
    assert x.shape == y.shape and proj.violation(x) <= 1e-9
    # against scipy's BVLS, polytope by polytope
    acc_fixed = proj.accel(np.zeros_like(y))  # b: the fixed points' share of the accelerations
    for p, k, c in [(0, 0, 0), (3, 2, 1), (6, 3, 2), (5, 1, 0)]:
        b = acc_fixed[p, k, :, c]
        res = lsq_linear(proj.L_inv, y[p, k, :, c] + proj.L_inv @ b, bounds=(-proj.u_max, proj.u_max), method="bvls",
                         tol=1e-12)
        ref = proj.L_inv @ (res.x - b)
        assert np.allclose(x[p, k, :, c], ref, atol=1e-7 * (1 + np.abs(ref).max())), (p, k, c)
