"""The fused native step (swarm_env.sim.kernels.native_step): the torch step's states, histories,
hazards and gradients in every mode, P0's draws, the float64 reference, NaN isolation,
checkpointing, threads, the argument checks and the fallbacks.

The references are the torch step (:func:`swarm_env.sim.physics.advance` with the native pair
kernel, so the two differ only in the integrator's rounding) and ``swarm_env.sim.reference`` (the
NumPy oracle, here with the native step in use)."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from swarm_env import MODES, Simulator, load_scenario
from swarm_env.sim import NonFiniteStateError, kernels
from swarm_env.sim.kernels import Evaluation, native_step
from swarm_env.sim.model import LOG_ZERO, Params

D64 = torch.float64
# a close, hot engagement: attrition and P0 removals from the first steps, a speed cap
HOT = dict(attacker_distance=5.0, attacker_spread=6.0, defender_radius=3.0, lambda_a=1.0, lambda_d=1.5, t_final=1.5)

pytestmark = pytest.mark.skipif(not native_step.available(), reason=f"native step: {native_step.status()}")


@contextlib.contextmanager
def torch_step():
    old = native_step.use_native_step(False)
    try:
        yield
    finally:
        native_step.use_native_step(old)


def _worst(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest difference relative to b's largest finite magnitude (0 for empty tensors)."""
    a, b = a.detach().double(), b.detach().double()
    if not b.numel():
        return 0.0
    fin = torch.isfinite(b)
    assert torch.equal(fin, torch.isfinite(a))
    assert torch.equal(a[~fin], b[~fin])
    if not fin.any():
        return 0.0
    return float((a[fin] - b[fin]).abs().max()) / max(float(b[fin].abs().max()), 1e-300)


def _state_worst(a, b) -> float:
    worst = 0.0
    for f in ("attacker_pos", "attacker_vel", "attacker_q", "defender_pos", "defender_vel", "defender_q", "hvu_q",
              "hvu_log_q", "t"):
        worst = max(worst, _worst(getattr(a, f), getattr(b, f)))
    for f in ("attacker_alive", "defender_alive", "hvu_alive", "step"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    return worst


def _controls(k: int, b: int, m: int, dtype, seed: int = 0, scale: float = 2.0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(b, m, 3, generator=g, dtype=D64) * 2 - 1).to(dtype) * scale for _ in range(k)]


def _both(fn):
    """fn() with the native step, then with the torch step."""
    got = fn()
    with torch_step():
        ref = fn()
    return got, ref


# -- forward: the torch step's states -----------------------------------------------------------
@pytest.mark.parametrize("vmax", [None, 2.0])
@pytest.mark.parametrize("mode", MODES)
def test_step_equals_the_torch_step_float64(mode, vmax):
    sc = load_scenario("small_20v5", mode=mode, defender_max_speed=vmax, **HOT)

    def run():
        sim = Simulator(sc, 3, seed=7, dtype=D64)
        sim.reset()
        states = []
        for u in _controls(sc.n_steps, 3, 5, D64, scale=3.0):  # beyond u_max: the clip acts
            states.append(sim.step(u))
        return states, sim._eval

    (got, ev_got), (ref, ev_ref) = _both(run)
    for a, b in zip(got, ref):
        assert _state_worst(a, b) <= 1e-12
    for f in ("force", "log_att", "log_def", "log_hvu"):
        assert _worst(getattr(ev_got, f), getattr(ev_ref, f)) <= 1e-12
    if mode in ("P0", "P3"):  # attrition really removed agents
        assert not ref[-1].attacker_alive.all()


@pytest.mark.parametrize("mode", MODES)
def test_step_many_is_one_call_equal_to_the_torch_loop(mode):
    sc = load_scenario("small_20v5", mode=mode, **HOT)

    def run():
        sim = Simulator(sc, 4, seed=3, dtype=D64)
        sim.reset()
        for u in _controls(sc.n_steps // 5, 4, 5, D64, seed=2):
            sim.step_many(u, 5)
        return sim.state

    got, ref = _both(run)
    assert _state_worst(got, ref) <= 1e-12


def test_float32_is_as_accurate_as_the_torch_step():
    """float32 in the fight (60 steps from step 600 of paper_100v25): the native step's distance to the
    float64 result is within float rounding and no larger than the torch step's."""
    sc = load_scenario("paper_100v25", mode="P2", t_final=40.0)

    def run(dtype):
        sim = Simulator(sc, 2, seed=1, dtype=D64)
        sim.reset()
        with torch.no_grad():
            sim.rollout(n_steps=600)  # into the engagement, in float64
        start = sim.state
        sim = Simulator(sc, 2, seed=1, dtype=dtype)
        sim.set_state(type(start)(**{k: v.to(dtype) if v.is_floating_point() else v for k, v in vars(start).items()}))
        return sim.rollout(n_steps=60, log_hazard=True)

    exact = run(D64)
    got, ref = _both(lambda: run(torch.float32))
    assert got.final.attacker_pos.dtype == torch.float32
    for f in ("attacker_q", "attacker_log_hazard"):
        e_got, e_ref = _worst(getattr(got, f), getattr(exact, f)), _worst(getattr(ref, f), getattr(exact, f))
        assert e_got <= max(2e-6, 2 * e_ref), f
    e_got, e_ref = _worst(got.final.attacker_pos, exact.final.attacker_pos), _worst(ref.final.attacker_pos,
                                                                                     exact.final.attacker_pos)
    assert e_got <= max(2e-5, 2 * e_ref)
    assert _worst(got.hvu_log_hazard[1:], exact.hvu_log_hazard[1:]) <= 1e-5


@pytest.mark.parametrize("dtype", [D64, torch.float32])
def test_p0_draws_and_removals_are_the_torch_steps(dtype):
    """The same uniforms (swarm_env.rng, for all n steps at once) and the same rule: the alive flags
    of every step equal the torch step's bit for bit; the dead stay dead and stop."""
    sc = load_scenario("small_20v5", mode="P0", **{**HOT, "t_final": 3.0})

    def run():
        sim = Simulator(sc, 16, seed=5, dtype=dtype)
        sim.reset()
        return sim.rollout(record_positions=True)

    got, ref = _both(run)
    assert torch.equal(got.attacker_q, ref.attacker_q) and torch.equal(got.defender_q, ref.defender_q)
    assert torch.equal(got.hvu_q, ref.hvu_q)
    assert torch.equal(got.final.attacker_alive, ref.final.attacker_alive)
    q = got.attacker_q
    assert (q[1:] <= q[:-1]).all() and (q[-1] < 1).any()  # dead stay dead, and some died
    dead = q[:-1] == 0
    moved = (got.attacker_pos[1:] != got.attacker_pos[:-1]).any(-1)
    assert not (dead & moved).any()
    assert (got.final.attacker_vel[~got.final.attacker_alive] == 0).all()
    tol = 1e-12 if dtype == D64 else 1e-5
    assert _worst(got.attacker_pos, ref.attacker_pos) <= tol


def test_the_reference_oracle_with_the_native_step():
    """swarm_env.reference (the NumPy oracle) against Simulator.step with the native step in use."""
    from swarm_env.sim import rng
    from swarm_env.sim.reference import RefState, reference_step

    for mode in MODES:
        sc = load_scenario("small_20v5", mode=mode, defender_max_speed=2.0, **HOT)
        sim = Simulator(sc, 2, seed=7, dtype=D64)
        assert sim._native_step()
        st = sim.reset()
        g = lambda t, b: t[b].numpy().astype(float)  # noqa: E731
        refs = [RefState(g(st.attacker_pos, b), g(st.attacker_vel, b), g(st.attacker_q, b),
                         g(st.attacker_alive, b).astype(bool), g(st.defender_pos, b), g(st.defender_vel, b),
                         g(st.defender_q, b), g(st.defender_alive, b).astype(bool), g(st.hvu_pos, b),
                         float(st.hvu_q[b]), bool(st.hvu_alive[b])) for b in range(2)]
        for u in _controls(sc.n_steps, 2, 5, D64, scale=3.0):
            omega = rng.uniform(sim._keys, sim._episode, rng.STREAM_P0, st.step, 26, D64).numpy()
            st = sim.step(u)
            refs = [reference_step(sc, r, u[i].numpy(), omega[i]) for i, r in enumerate(refs)]
        for i, r in enumerate(refs):
            np.testing.assert_allclose(st.attacker_pos[i].numpy(), r.x, rtol=1e-8, atol=1e-9)
            np.testing.assert_allclose(st.defender_pos[i].numpy(), r.s, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(st.attacker_q[i].numpy(), r.qa, rtol=1e-9, atol=1e-12)
            assert st.hvu_q[i].item() == pytest.approx(r.q0, rel=1e-9, abs=1e-12)
            assert st.attacker_alive[i].numpy().tolist() == r.alive_a.tolist()


# -- the log-space hazards ---------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [D64, torch.float32])
def test_hazards_equal_log_hazards_at_every_distance(dtype):
    """The C hazards against kernels.log_hazards from contact to thousands of units (erfc arguments
    from 0 through the series' and the asymptotic ranges to ~1e5), weights 0 included."""
    sc = load_scenario("paper_100v25", n_attackers=40, n_defenders=9, lambda_a=1.0, lambda_d=2.5)
    p = Params.from_scenario(sc)
    g = torch.Generator().manual_seed(0)
    b = 3
    scale = torch.logspace(-2, 2.5, 40, dtype=D64)[None, :, None]
    x = torch.randn(b, 40, 3, generator=g, dtype=D64) * scale
    s = torch.randn(b, 9, 3, generator=g, dtype=D64) * 3
    h = torch.zeros(b, 3, dtype=D64)
    ea = torch.rand(b, 40, generator=g, dtype=D64)
    ed = torch.rand(b, 9, generator=g, dtype=D64)
    ea[:, :3] = 0.0
    ed[0] = 0.0  # engagement 0: no defender fires
    args = [t.to(dtype) for t in (x, s, h, ea, ed)]
    ref_h, ref_a = kernels.log_hazards(p, *args)
    lh, la = native_step.log_hazards(p, "P2", *args)
    # relative to each value's own size (the hazards span hundreds of thousands of e-folds)
    rel = lambda a, r: float(((a.double() - r.double()).abs() / r.double().abs().clamp(min=1.0)).max())  # noqa: E731
    if dtype == D64:
        assert rel(lh, ref_h) <= 1e-13 and rel(la, ref_a) <= 1e-13
    else:  # against float64: within float rounding, and as close as torch's float32 (both form differences)
        exact_h, exact_a = kernels.log_hazards(p, x, s, h, ea, ed)
        assert rel(lh, exact_h) <= 2e-7 and rel(la, exact_a) <= 2e-6
        assert rel(la, exact_a) <= 2 * rel(ref_a, exact_a)
    assert (la[0] == LOG_ZERO).all()
    assert float(ref_a.min()) < -1e4  # the far tail was exercised


@pytest.mark.parametrize("mode", ["P1", "P2", "P3"])
def test_prescribed_rollout_values_and_gradients_float64(mode):
    """The optimisers' path: rollout(defender_pos=..., log_hazard=True), one native call forward and
    one backward; its values and the gradient of a loss on every output equal the torch step's."""
    sc = load_scenario("small_20v5", mode=mode, t_final=6.0, attacker_distance=8.0, defender_radius=3.0,
                       lambda_a=0.5, lambda_d=0.6)

    def run():
        sim = Simulator(sc, 2, seed=3, dtype=D64)
        st = sim.reset()
        g = torch.Generator().manual_seed(1)
        walk = 0.02 * torch.randn(sc.n_steps + 1, 2, 5, 3, generator=g, dtype=D64).cumsum(0)
        traj = (st.defender_pos[None] + walk).requires_grad_(True)
        h = sim.rollout(defender_pos=traj, log_hazard=True, record_positions=True)
        loss = (h.hvu_log_hazard[-1].sum() + 0.3 * h.attacker_log_hazard.sum() + h.attacker_q.sum()
                - h.hvu_log_q[-1].sum() + 0.1 * h.defender_q.sum() + 0.01 * h.final.attacker_vel.sum()
                + 0.01 * h.attacker_pos.sum() + 0.1 * h.final.defender_vel.sum())
        loss.backward()
        return h, traj.grad

    (got, g_got), (ref, g_ref) = _both(run)
    for f in ("hvu_q", "attacker_q", "defender_q", "hvu_log_q", "attacker_log_hazard", "attacker_pos"):
        assert _worst(getattr(got, f), getattr(ref, f)) <= 1e-12, f
    assert _worst(got.hvu_log_hazard[1:], ref.hvu_log_hazard[1:]) <= 1e-12
    assert _state_worst(got.final, ref.final) <= 1e-12
    assert _worst(g_got, g_ref) <= 1e-11
    assert float(g_ref.abs().max()) > 0


@pytest.mark.parametrize("mode", MODES)
def test_gradients_wrt_accelerations_and_the_initial_state(mode):
    """Held accelerations (step_many) and the initial state (through set_state's evaluation):
    the gradients of the torch step. P0: through the forces only (its flags have no gradient)."""
    sc = load_scenario("small_20v5", mode=mode, defender_max_speed=1.5, **HOT)

    def run():
        sim = Simulator(sc, 2, seed=4, dtype=D64)
        st = sim.reset()
        x = st.attacker_pos.clone().requires_grad_(True)
        v = (0.1 * torch.ones_like(st.attacker_vel)).requires_grad_(True)
        w = (0.2 * torch.ones_like(st.defender_vel)).requires_grad_(True)
        from dataclasses import replace

        sim.set_state(replace(st, attacker_pos=x, attacker_vel=v, defender_vel=w))
        us = [u.requires_grad_(True) for u in _controls(3, 2, 5, D64, seed=9, scale=1.5)]
        for u in us:
            sim.step_many(u, 4)
        f = sim.state
        loss = f.attacker_pos.pow(2).sum() * 1e-3 + f.attacker_vel.sum() + f.defender_pos.sum() + f.defender_vel.sum()
        if mode != "P0":
            loss = loss + f.attacker_q.sum() + f.defender_q.sum() + f.hvu_log_q.sum()
        loss = loss + sim._eval.force.sum() * 0.01
        grads = torch.autograd.grad(loss, [x, v, w, *us])
        return grads

    got, ref = _both(run)
    for a, b in zip(got, ref):
        assert _worst(a, b) <= 1e-11
        assert torch.isfinite(a).all()


def test_closed_loop_rollout_with_hazards_and_gradient():
    """A feedback controller called every step (APG's path): per-step native calls chained by autograd."""
    sc = load_scenario("small_20v5", mode="P2", t_final=2.0, attacker_distance=6.0, defender_radius=3.0)
    gain = torch.tensor(0.3, dtype=D64)

    def run():
        k = gain.clone().requires_grad_(True)
        sim = Simulator(sc, 2, seed=1, dtype=D64)
        sim.reset()
        ctrl = lambda st: k * (st.attacker_pos.mean(1, keepdim=True) - st.defender_pos)  # noqa: E731
        h = sim.rollout(ctrl, log_hazard=True)
        (h.hvu_log_hazard[-1].sum() + h.attacker_log_hazard.sum()).backward()
        return h.attacker_log_hazard, k.grad

    (la, g), (la_ref, g_ref) = _both(run)
    assert _worst(la, la_ref) <= 1e-12
    assert abs(float(g) - float(g_ref)) <= 1e-10 * abs(float(g_ref)) and float(g_ref) != 0


def test_gradcheck_tiny():
    """torch.autograd.gradcheck of the native steps in every input (P2, hazards, prescribed positions)."""
    sc = load_scenario(None, n_attackers=3, n_defenders=2, mode="P2", attacker_distance=3.0, attacker_spread=2.0,
                       defender_radius=2.0, lambda_a=2.0, lambda_d=2.0, t_final=1.0)
    sim = Simulator(sc, 2, seed=0, dtype=D64)
    st = sim.reset()
    ev = sim._eval
    g = torch.Generator().manual_seed(0)
    s_seq = st.defender_pos[None] + 0.05 * torch.randn(4, 2, 2, 3, generator=g, dtype=D64).cumsum(0)
    v0 = 0.1 * torch.randn(2, 3, 3, generator=g, dtype=D64)
    leaves = [st.attacker_pos, v0, st.attacker_q * 0.9, st.defender_q * 0.8, ev.force, ev.log_att, s_seq]
    leaves = [t.clone().requires_grad_(True) for t in leaves]
    from dataclasses import replace

    def f(x, v, qa, qd, force, la, s):
        s0 = replace(st, attacker_pos=x, attacker_vel=v, attacker_q=qa, defender_q=qd)
        e0 = Evaluation(force, la, ev.log_def, ev.log_hvu)
        new, e1, ex = sim._native_advance(s0, e0, n=4, s_seq=s, log_hazard=True)
        return (new.attacker_pos, new.attacker_vel, new.attacker_q, new.defender_vel, e1.force, e1.log_def,
                ex.hvu_log_q, ex.hvu_log_hazard, ex.attacker_log_hazard)

    assert torch.autograd.gradcheck(f, leaves, eps=1e-6, atol=1e-7, rtol=1e-5)


# -- robustness ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
def test_a_nan_engagement_gives_nan_and_leaves_the_others(mode):
    sc = load_scenario("small_20v5", mode=mode, **HOT)
    sim = Simulator(sc, 3, seed=2, dtype=D64)
    st = sim.reset()
    bad = st.attacker_pos.clone()
    bad[1, 4, 0] = float("nan")
    traj = st.defender_pos[None].expand(11, -1, -1, -1).clone().requires_grad_(True)
    from dataclasses import replace

    def corrupt():  # past set_state's check, as an overflow inside a step would leave it
        sim._state = replace(st, attacker_pos=bad)
        sim._eval = sim._evaluate(sim._state)

    corrupt()
    with pytest.raises(NonFiniteStateError, match=r"engagement\(s\) \[1\] became NaN"):  # the rollout's check
        sim.rollout(defender_pos=traj, n_steps=10, log_hazard=mode != "P0")
    clean = Simulator(sc, 3, seed=2, dtype=D64)
    clean.reset()
    h0 = clean.rollout(defender_pos=traj.detach(), n_steps=10)
    corrupt()
    new, _, ex = sim._native_advance(sim.state, sim._eval, n=10, s_seq=traj[1:].contiguous(), log_hazard=mode != "P0")
    assert torch.isnan(new.attacker_pos[1]).all() and torch.isnan(ex.attacker_q[:, 1]).all()
    keep = [0, 2]
    assert torch.equal(new.attacker_pos[keep], h0.final.attacker_pos[keep])
    assert torch.equal(ex.attacker_q[:, keep], h0.attacker_q[1:, keep])
    loss = new.attacker_vel[keep].sum() + (ex.hvu_log_hazard[:, keep].sum() if mode != "P0" else 0.0)
    (gr,) = torch.autograd.grad(loss, [traj])  # the backward runs over the NaN engagement too
    assert torch.isfinite(gr[:, keep]).all()


def test_checkpointed_gradient_equals_the_full_tape(monkeypatch):
    """Over the tape budget the forward keeps every K-th state and the backward re-runs each segment:
    the same gradients, bit for bit."""
    sc = load_scenario("small_20v5", mode="P2", t_final=5.0, attacker_distance=8.0, defender_radius=3.0)

    def grad():
        sim = Simulator(sc, 3, seed=0, dtype=D64)
        st = sim.reset()
        traj = st.defender_pos[None].expand(sc.n_steps + 1, -1, -1, -1).clone().requires_grad_(True)
        h = sim.rollout(defender_pos=traj, log_hazard=True)
        (h.hvu_log_hazard[-1].sum() + h.attacker_q[-1].sum() + h.final.attacker_vel.sum()).backward()
        return traj.grad

    full = grad()
    monkeypatch.setattr(native_step, "TAPE_BUDGET_BYTES", 20_000)
    assert torch.equal(grad(), full)


def test_threads_and_batch_splits_are_bit_identical():
    sc = load_scenario("small_20v5", mode="P0", **HOT)

    def run(threads: int, b: int):
        old = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            sim = Simulator(sc, b, seed=list(range(b)), dtype=torch.float32)
            sim.reset()
            return sim.rollout().final
        finally:
            torch.set_num_threads(old)

    one, two = run(1, 6), run(2, 6)
    assert _state_worst(one, two) == 0.0
    single = run(1, 1)
    assert torch.equal(single.attacker_pos[0], one.attacker_pos[0])


def test_usable_only_where_the_native_path_applies(monkeypatch):
    sim = Simulator(load_scenario("small_20v5"), 1, seed=0)
    assert sim._native_step()
    assert not Simulator(load_scenario("small_20v5", interaction="neighbor"), 1, seed=0)._native_step()
    assert not Simulator(load_scenario("small_20v5", compile_kernel=True), 1, seed=0)._native_step()
    old = kernels.use_native_kernel(False)
    try:
        assert not sim._native_step()  # the torch kernel pinned: the torch step
    finally:
        kernels.use_native_kernel(old)
    with torch_step():
        assert not sim._native_step()
    sim.reset()
    sim.set_state(type(sim.state)(**{**vars(sim.state), "hvu_pos": sim.state.hvu_pos.clone().requires_grad_(True)}))
    assert not sim._native_step()  # a differentiated HVU position: the torch step


def test_optimizer_objective_and_gradient_equal_the_torch_step():
    from agents.optimizer import TrajectoryObjective

    sc = load_scenario("small_20v5", t_final=8.0, attacker_distance=10.0)
    obj = TrajectoryObjective(sc, "P2", 0, 8, "float64")
    x = obj.stationary_free() + 0.3
    x = obj.projection(x)
    (j, g, _), (j_ref, g_ref, _) = _both(lambda: obj.evaluate(x, grad=True))
    assert abs(j - j_ref).max() <= 1e-12 * abs(j_ref).max()
    assert np.abs(g - g_ref).max() <= 1e-10 * np.abs(g_ref).max()


def _run(code: str, **env) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                          env={**os.environ, **env}, timeout=300)


def test_swarm_no_native_falls_back_to_the_torch_step():
    r = _run("""
        from swarm_env import Simulator, load_scenario
        from swarm_env.sim.kernels import native_step
        sim = Simulator(load_scenario("small_20v5", t_final=1.0), 2, seed=0)
        h = sim.rollout(reset=True)
        print(native_step.status(), sim._native_step(), float(h.final.attacker_pos.sum()))
    """, SWARM_NO_NATIVE="1")
    assert r.returncode == 0, r.stderr
    assert "disabled by SWARM_NO_NATIVE False" in r.stdout


def test_no_compiler_falls_back_to_the_torch_step(tmp_path):
    r = _run("""
        from swarm_env import Simulator, load_scenario
        from swarm_env.sim.kernels import native_step
        sim = Simulator(load_scenario("small_20v5", t_final=1.0), 2, seed=0)
        h = sim.rollout(reset=True)
        print(native_step.available(), sim._native_step(), float(h.final.attacker_pos.sum()))
    """, CC=str(tmp_path / "no-such-cc"), SWARM_NATIVE_CACHE=str(tmp_path / "cache"))
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("False False")


# -- argument checks: every argument before any C call -----------------------------------------------
D64_EMPTY = torch.empty(0, dtype=D64)


def _hot_sim(mode: str = "P2", b: int = 2, dtype=D64) -> Simulator:
    sim = Simulator(load_scenario("small_20v5", mode=mode, **HOT), b, seed=0, dtype=dtype)
    sim.reset()
    return sim


@pytest.mark.parametrize(("make", "match"), [
    (lambda st: dict(u=torch.zeros(2, 4, 3, dtype=D64)), "control must have shape"),
    (lambda st: dict(u=torch.zeros(2, 5, 3, dtype=torch.float32)), "control has dtype torch.float32"),
    (lambda st: dict(u=torch.zeros(2, 5, 3, dtype=D64, device="meta")), "control is on meta"),
    (lambda st: dict(u=torch.zeros(3, 2, 5, 3, dtype=D64)), "control must have shape"),  # 3 per-step rows, n = 2
    (lambda st: dict(s_seq=torch.zeros(2, 3, 5, 3, dtype=D64)), "control must have shape"),  # batch 3 != 2
    (lambda st: dict(s_seq=torch.zeros(2, 2, 5, 3, dtype=D64), w_seq=torch.zeros(2, 2, 5, dtype=D64)),
     "defender_vel sequence must have shape"),
])
def test_bad_arguments_are_refused_before_the_c_call(make, match):
    sim = _hot_sim()
    st, ev = sim.state, sim._eval
    with pytest.raises(ValueError, match=match):
        sim._native_advance(st, ev, n=2, **make(st))
    bad_state = type(st)(**{**vars(st), "attacker_q": st.attacker_q[:, :5]})
    with pytest.raises(ValueError, match="attacker_q must have shape"):
        sim._native_advance(bad_state, ev, n=1)
    bad_state = type(st)(**{**vars(st), "attacker_alive": st.attacker_alive.to(D64)})
    with pytest.raises(ValueError, match="attacker_alive has dtype"):
        sim._native_advance(bad_state, ev, n=1)
    with pytest.raises(ValueError, match="log_def must have shape"):
        sim._native_advance(st, Evaluation(ev.force, ev.log_att, ev.log_def[:1], ev.log_hvu), n=1)
    with pytest.raises(ValueError, match="n must be a positive int"):
        sim._native_advance(st, ev, n=0)
    with pytest.raises(TypeError, match="hvu_q must be a tensor"):
        sim._native_advance(type(st)(**{**vars(st), "hvu_q": 1.0}), ev, n=1)
    # the C entry itself: strided inputs are refused (advance makes them contiguous first)
    cfg = native_step._Cfg(sim.params, "P2", 1, 0, False, False, False)
    ins = [st.attacker_pos, st.attacker_vel, st.attacker_q, st.defender_pos, st.defender_vel, st.defender_q, st.hvu_q,
           st.hvu_log_q, st.hvu_pos, ev.force, ev.log_att, ev.log_def, ev.log_hvu, st.attacker_alive,
           st.defender_alive, st.hvu_alive, torch.zeros(2, 3, 5, dtype=D64).transpose(1, 2), D64_EMPTY, D64_EMPTY]
    with pytest.raises(ValueError, match="control must be contiguous"):
        native_step._forward(cfg, ins, 0)
    ins[16] = ins[16].contiguous()
    assert native_step._forward(cfg, ins, 0)[0].shape == (2, 20, 3)
    u = torch.linspace(-1, 1, 30, dtype=D64).view(2, 3, 5).transpose(1, 2)
    a = sim._native_advance(st, ev, n=2, u=u)[0]
    assert torch.equal(a.defender_pos, sim._native_advance(st, ev, n=2, u=u.contiguous())[0].defender_pos)


def test_the_backward_checks_the_tape_and_every_output_gradient():
    sim = _hot_sim()
    st = sim.state
    cfg = native_step._Cfg(sim.params, "P2", 3, 0, False, False, False)
    tape = torch.zeros(2, 4, native_step._tape_size(20, 5), dtype=D64)
    grads = [None] * 20
    assert native_step.check_tape_inputs(cfg, tape, st.hvu_pos, torch.zeros(2, 5, 3, dtype=D64), grads, 20) == (2, 20, 5)
    with pytest.raises(ValueError, match="the tape must have shape"):
        native_step._backward(cfg, tape[:, :3], st.hvu_pos, torch.zeros(2, 5, 3, dtype=D64), grads, 20)
    bad = list(grads)
    bad[13] = torch.zeros(3, 2, 19, dtype=D64)  # the attacker_q history with one attacker too few
    with pytest.raises(ValueError, match="the gradient of attacker_q history must have shape"):
        native_step._backward(cfg, tape, st.hvu_pos, torch.zeros(2, 5, 3, dtype=D64), bad, 20)
    bad[13] = None
    bad[18] = torch.zeros(3, 2, dtype=D64)  # a hazard gradient where the forward had no hazards
    with pytest.raises(ValueError, match="hvu_log_hazard must be empty"):
        native_step._backward(cfg, tape, st.hvu_pos, torch.zeros(2, 5, 3, dtype=D64), bad, 20)
    with pytest.raises(ValueError, match="e_def must have shape"):
        native_step.log_hazards(sim.params, "P2", st.attacker_pos, st.defender_pos, st.hvu_pos, st.attacker_q,
                                st.defender_q[:, :4])


def test_the_step_library_loaded_after_the_pair_kernel_is_itself():
    """Both libraries are loaded through verified files (/proc/self/fd/N); the second one, whose
    descriptor number could be the first one's again, is itself, not the pair kernel (dlopen knows
    libraries by that name). In a fresh process, from the cache the suite has built."""
    r = _run("""
        from swarm_env.sim.kernels import native, native_step
        assert native.available()
        print(native_step.available(), native_step.status())
    """)
    assert r.returncode == 0 and r.stdout.startswith("True in use"), r.stderr + r.stdout


@pytest.mark.slow
def test_the_step_library_is_built_under_the_trust_rule(tmp_path):
    """The step library goes through native.build: a private folder, a SHA-256 sidecar; a damaged
    library is rebuilt, never loaded (two builds: about a minute)."""
    cache = tmp_path / "cache"
    code = """
        from swarm_env.sim.kernels import native, native_step
        assert native.available()
        print(native_step.available(), native_step.status())
    """
    r = _run(code, SWARM_NATIVE_CACHE=str(cache))
    assert r.returncode == 0 and r.stdout.startswith("True in use"), r.stderr + r.stdout
    libs = sorted(cache.glob("step-*.so"))
    assert len(libs) == 1 and (cache / (libs[0].name + ".sha256")).exists()
    assert (cache.stat().st_mode & 0o077) == 0
    size = libs[0].stat().st_size
    libs[0].write_bytes(libs[0].read_bytes()[: size // 2])  # damaged
    r = _run(code, SWARM_NATIVE_CACHE=str(cache))
    assert r.returncode == 0 and r.stdout.startswith("True in use"), r.stderr
    assert libs[0].stat().st_size == size
