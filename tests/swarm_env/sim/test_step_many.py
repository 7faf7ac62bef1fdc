"""Simulator.step_many: n physics steps with a held control, eager (exact) and compiled (to rounding).

The compiled checks compile one decision function each (about 5-25 s on a loaded 2-core CPU, less
with a warm inductor cache); the default run compiles a single key (P0, float32, B = 1, n = 3, the
ParallelEnv's readout), shared by the simulator and the environment test. The other modes, float64
and the bare step_many (no readout) are marked slow.
"""

from __future__ import annotations

import warnings
from dataclasses import fields, replace

import numpy as np
import pytest
import torch

from swarm_env import MODES, Simulator, load_scenario
from swarm_env.envs.episode import EngagementCore, make_config
from swarm_env.envs.hvu_defense_v0 import parallel_env
from swarm_env.sim import compilation, kernels

D64 = torch.float64
N_SUB = 3
# a close, hot engagement: attrition (and P0 removals) from the first steps
HOT = dict(attacker_distance=4.0, attacker_spread=6.0, defender_radius=3.0, lambda_a=1.0, lambda_d=1.0, t_final=3.0)


@pytest.fixture(autouse=True)
def _compilation_on(compile_enabled):
    """These tests compile (the suite's conftest turns compilation off by default)."""


def _hot(mode: str, **kw):
    return load_scenario("small_20v5", mode=mode, **{**HOT, **kw})


def _controls(k: int, b: int, dtype, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [(torch.rand(b, 5, 3, generator=g, dtype=dtype) * 2 - 1) * 2.0 for _ in range(k)]


def _assert_close(a, b, rtol: float, exact_flags: bool = True) -> None:
    """Every float field within rtol of its field's scale; bool and int fields identical."""
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if not x.is_floating_point():
            assert torch.equal(x, y), f.name
            continue
        fin = torch.isfinite(x)
        assert torch.equal(fin, torch.isfinite(y)), f.name
        assert torch.equal(x[~fin], y[~fin]), f.name
        if fin.any():
            scale = x[fin].abs().max().clamp(min=1.0)
            err = (x[fin] - y[fin]).abs().max()
            assert err <= rtol * scale, f"{f.name}: max error {float(err):.3g} (scale {float(scale):.3g})"


def _assert_equal(a, b) -> None:
    for f in fields(a):
        assert torch.equal(getattr(a, f.name), getattr(b, f.name)), f.name


def _twins(sc, b: int, seed, dtype=D64) -> tuple[Simulator, Simulator]:
    """Two simulators reset to the same engagements."""
    sims = tuple(Simulator(sc, b, seed=seed, dtype=dtype) for _ in range(2))
    for sim in sims:
        sim.reset()
    return sims


# -- eager: exactly n step() calls -----------------------------------------------------------------
@pytest.mark.parametrize("mode", MODES)
def test_eager_step_many_equals_n_steps_exactly(mode):
    sc = _hot(mode)
    ref, got = _twins(sc, 3, 11)
    for u in _controls(sc.n_steps // N_SUB, 3, D64):
        for _ in range(N_SUB):
            ref.step(u)
        got.step_many(u, N_SUB)
        _assert_equal(ref.state, got.state)
        for f in ("force", "log_att", "log_def", "log_hvu"):
            assert torch.equal(getattr(ref._eval, f), getattr(got._eval, f))
    if mode in ("P0", "P3"):  # attrition really removed agents
        assert not ref.state.attacker_alive.all()
    assert bool(got.done.all())


def _env_readout(mode: str = "P0", view: str = "defenders"):
    """The readout the ParallelEnv of _run_env uses (same key: the compiled function is shared)."""
    return EngagementCore(make_config(mode=mode, action_repeat=N_SUB, **HOT)).readout(view)


@pytest.mark.parametrize("mode", MODES)
def test_eager_decide_is_step_many_then_readout(mode):
    ref, got = _twins(_hot(mode), 3, 4)
    for view in ("defenders", "global", "none"):
        readout = _env_readout(mode, view)
        u = _controls(1, 3, D64, seed=7)[0]
        before = ref.state
        after = ref.step_many(u, N_SUB)
        st, out = got.decide(u, N_SUB, readout)
        _assert_equal(after, st)
        want = readout(before, after)
        assert len(out) == len(want) == 5
        for w, g in zip(want, out):
            assert torch.equal(w, g)
    reward, terminated, active, summ, obs = out
    assert reward.shape == (3,) and reward.dtype == D64 and summ.shape == (3, 7)
    assert terminated.shape == (3,) and active.shape == (3, 5) and active.dtype == torch.bool
    assert obs.shape == (3, 0)  # view "none"


def test_readout_rules():
    """Reward = Q_0 difference, P0 termination on the HVU's or the last attacker's death."""
    sc = _hot("P0")
    sim = Simulator(sc, batch_size=2, seed=0, dtype=D64)
    before = sim.reset()
    after = replace(before, hvu_q=torch.tensor([1.0, 0.0], dtype=D64), hvu_alive=torch.tensor([True, False]))
    reward, terminated, active, summ, obs = _env_readout("P0")(before, after)
    assert reward.tolist() == [0.0, -1.0]
    assert terminated.tolist() == [False, True]
    assert active.all()  # every defender alive at the start
    assert summ[:, 0].tolist() == [1.0, 0.0] and summ[:, 1].tolist() == [1.0, 0.0]
    assert summ[:, 2].tolist() == [20.0, 20.0] and summ[:, 3].tolist() == [5.0, 5.0]
    assert obs.shape == (2, 5, make_config(mode="P0", **HOT).obs.obs_dim) and obs.dtype == torch.float32
    with pytest.raises(ValueError, match="view"):
        EngagementCore(make_config(mode="P0", **HOT)).readout("pixels")


def test_step_many_u_none_is_zero_and_n_one_is_step():
    sc = _hot("P2")
    a, b = (Simulator(sc, 2, seed=1, dtype=D64) for _ in range(2))
    a.reset()
    b.reset()
    a.step_many(None, 4)
    for _ in range(4):
        b.step(torch.zeros(2, 5, 3, dtype=D64))
    _assert_equal(a.state, b.state)
    u = _controls(1, 2, D64)[0]
    a.step_many(u, 1)
    b.step(u)
    _assert_equal(a.state, b.state)


def test_step_many_contracts_leave_the_state_untouched():
    sc = _hot("P0")
    sim = Simulator(sc, 2, seed=2)
    with pytest.raises(RuntimeError, match="reset"):
        sim.step_many(None, 2)
    sim.reset()
    st = sim.state
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="positive int"):
            sim.step_many(None, bad)
    with pytest.raises(ValueError, match="expected shape"):
        sim.step_many(torch.zeros(2, 4, 3), 2)
    u = torch.zeros(2, 5, 3)
    u[1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="defender 3 of engagement 1"):
        sim.step_many(u, 2, compiled=True)  # validated before anything is compiled or run
    with pytest.raises(RuntimeError, match="past t_final"):
        sim.step_many(None, sc.n_steps + 1)
    assert sim.state is st
    sim.step_many(None, sc.n_steps)  # exactly to t_final is fine
    done = sim.state
    with pytest.raises(RuntimeError, match="already reached t_final"):
        sim.step_many(None, 1)
    assert sim.state is done


def test_neighbor_path_runs_eagerly_when_compiled_is_asked(monkeypatch):
    def broken(*args, **kwargs):
        raise AssertionError("torch.compile must not be called for the neighbour path")

    monkeypatch.setattr(torch, "compile", broken)
    sc = _hot("P2", interaction="neighbor")
    a, b = (Simulator(sc, 1, seed=4, dtype=D64) for _ in range(2))
    a.reset()
    b.reset()
    u = _controls(1, 1, D64)[0]
    a.step_many(u, N_SUB, compiled=True)
    for _ in range(N_SUB):
        b.step(u)
    _assert_equal(a.state, b.state)


# -- fallback ----------------------------------------------------------------------------------------
@pytest.fixture
def fresh_decisions():
    compilation.reset_compiled_decisions()
    yield
    compilation.reset_compiled_decisions()


def test_failed_compilation_warns_once_and_runs_eagerly(monkeypatch, fresh_decisions):
    def broken(*args, **kwargs):
        def fn(*a, **k):
            raise RuntimeError("no C++ compiler (simulated)")
        return fn

    monkeypatch.setattr(torch, "compile", broken)
    sc = _hot("P0")
    ref, got = (Simulator(sc, 2, seed=5) for _ in range(2))
    ref.reset()
    got.reset()
    controls = _controls(4, 2, torch.float32)
    with pytest.warns(RuntimeWarning, match="running it eagerly"):
        got.step_many(controls[0], N_SUB, compiled=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        for u in controls[1:]:
            got.step_many(u, N_SUB, compiled=True)
    for u in controls:
        ref.step_many(u, N_SUB)
    _assert_equal(ref.state, got.state)  # bit-identical: it is the eager loop
    assert "no C++ compiler" in compilation._decisions["failed"]


def test_cpp_wrapper_failure_retries_default_options(monkeypatch, fresh_decisions):
    """A failing C++-wrapper build is retried with inductor's default options, without a warning.

    The stand-in compiler returns the pure decision function itself for the retry, so this also
    checks that function (uncompiled) against the eager loop, bit for bit, in every mode.
    """
    calls = []

    def fake_compile(fn, **kwargs):
        calls.append(kwargs.get("options"))
        if kwargs.get("options"):
            def broken(*a, **k):
                raise RuntimeError("C++ wrapper build failed (simulated)")
            return broken
        assert kwargs == {"fullgraph": True, "dynamic": False, "options": None}
        return fn

    monkeypatch.setattr(torch, "compile", fake_compile)
    # bit for bit: the pure function is the torch step (the native step agrees to float rounding)
    monkeypatch.setitem(kernels.native_step._ENABLED, "on", False)
    for mode in MODES:
        sc = _hot(mode)
        ref, got = (Simulator(sc, 2, seed=8) for _ in range(2))
        ref.reset()
        got.reset()
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            for u in _controls(6, 2, torch.float32):
                got.step_many(u, N_SUB, compiled=True)
                ref.step_many(u, N_SUB)
                _assert_equal(ref.state, got.state)
    assert calls == [{"cpp_wrapper": True}, None] * len(MODES)  # one key per mode, cached after
    assert compilation._decisions["failed"] is None


def test_environment_switch_disables_compiled_decisions(monkeypatch, fresh_decisions):
    monkeypatch.setenv("SWARM_NO_COMPILE", "1")
    sc = _hot("P2")
    ref, got = (Simulator(sc, 1, seed=6) for _ in range(2))
    ref.reset()
    got.reset()
    u = _controls(1, 1, torch.float32)[0]
    with pytest.warns(RuntimeWarning, match="SWARM_NO_COMPILE"):
        got.step_many(u, N_SUB, compiled=True)
    ref.step_many(u, N_SUB)
    _assert_equal(ref.state, got.state)


def test_env_compile_option_is_plumbed_and_on_by_default(monkeypatch):
    assert parallel_env().config.compile is True
    assert parallel_env(compile=None).config.compile is True
    assert parallel_env(compile=False).config.compile is False
    with pytest.raises(ValueError, match="compile"):
        parallel_env(compile="yes")
    monkeypatch.setenv("SWARM_NO_COMPILE", "1")  # the switch turns the default off (silently)
    assert parallel_env().config.compile is False
    assert parallel_env(compile=True).config.compile is True  # then warns and runs eagerly


# -- compiled: equal to eager to rounding ----------------------------------------------------------------
def _check_compiled_matches_eager(mode: str, dtype, rtol: float, b: int = 1, readout=None) -> None:
    """Compiled step_many (or decide with ``readout``) against the eager loop, every decision."""
    sc = _hot(mode)
    ref, got = _twins(sc, b, [21 + i for i in range(b)], dtype)
    for u in _controls(sc.n_steps // N_SUB, b, dtype, seed=1):
        before = ref.state
        for _ in range(N_SUB):
            ref.step(u)
        if readout is None:
            got.step_many(u, N_SUB, compiled=True)
        else:
            _, out = got.decide(u, N_SUB, readout, compiled=True)
            for w, g in zip(readout(before, ref.state), out, strict=True):
                if w.is_floating_point():
                    torch.testing.assert_close(g, w, rtol=rtol, atol=rtol)
                else:
                    assert torch.equal(g, w)
        _assert_close(ref.state, got.state, rtol)
        _assert_close(ref._eval, got._eval, rtol)
    assert compilation._decisions["failed"] is None, compilation._decisions["failed"]
    assert compilation.decision_compile_seconds() > 0
    if mode in ("P0", "P3"):
        assert not ref.state.attacker_alive.all()  # removals happened and agreed exactly
    # the compiled function is cached: a second simulator reuses it
    keys = len(compilation._decisions["fns"])
    other = Simulator(sc, b, seed=3, dtype=dtype)
    other.reset()
    if readout is None:
        other.step_many(None, N_SUB, compiled=True)
    else:
        other.decide(None, N_SUB, readout, compiled=True)
    assert len(compilation._decisions["fns"]) == keys


def test_compiled_decide_matches_eager_p0_float32():
    """Physics and readout in one compiled graph (the key the ParallelEnv test below reuses)."""
    _check_compiled_matches_eager("P0", torch.float32, 1e-5, readout=_env_readout("P0"))


@pytest.mark.slow
def test_compiled_step_many_matches_eager_p0_float32():
    _check_compiled_matches_eager("P0", torch.float32, 1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["P1", "P2", "P3"])
def test_compiled_step_many_matches_eager_float32(mode):
    _check_compiled_matches_eager(mode, torch.float32, 1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("mode", MODES)
def test_compiled_step_many_matches_eager_float64_batched(mode):
    _check_compiled_matches_eager(mode, D64, 1e-10, b=3)


# -- environments ------------------------------------------------------------------------------------------
def _run_env(compile: bool, decisions: int = 12, mode: str = "P0") -> list:
    env = parallel_env(mode=mode, action_repeat=N_SUB, compile=compile, **HOT)
    obs, _ = env.reset(seed=9)
    rng = np.random.default_rng(0)
    out = [obs]
    for _ in range(decisions):
        if not env.agents:
            break
        actions = {a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents}
        out.append(env.step(actions))
    return out, env.simulator.state


def test_parallel_env_compile_matches_eager():
    _check_env_compile_matches_eager("P0")


def test_default_env_is_compiled_and_matches_compile_false_over_an_episode(monkeypatch):
    """The default (no compile argument) runs every decision compiled (the key of the test above, reused)."""
    used = []
    real = compilation.compiled_decision

    def counting(*args, **kwargs):
        out = real(*args, **kwargs)
        used.append(out is not None)
        return out

    monkeypatch.setattr(compilation, "compiled_decision", counting)
    (ref, ref_st), (got, got_st) = _run_env(False, decisions=10**6), _run_env(None, decisions=10**6)
    assert len(used) == len(got) - 1 and all(used), "every decision of the default env ran compiled"
    assert len(ref) == len(got)
    for (obs_r, rew_r, term_r, trunc_r, info_r), (obs_g, rew_g, term_g, trunc_g, info_g) in zip(ref[1:], got[1:]):
        assert obs_r.keys() == obs_g.keys() and term_r == term_g and trunc_r == trunc_g
        for a in obs_r:
            np.testing.assert_allclose(obs_g[a], obs_r[a], rtol=1e-5, atol=1e-5)
            assert rew_g[a] == pytest.approx(rew_r[a], abs=1e-6)
            assert info_g[a]["attackers_alive"] == info_r[a]["attackers_alive"]
    _, _, term, trunc, _ = ref[-1]
    assert all(term[a] or trunc[a] for a in term)  # the episode ran to its end
    assert not ref_st.attacker_alive.all()
    _assert_close(ref_st, got_st, 1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["P1", "P2", "P3"])
def test_parallel_env_compile_matches_eager_other_modes(mode):
    _check_env_compile_matches_eager(mode)


def _check_env_compile_matches_eager(mode: str) -> None:
    # eagerly the pair terms come from the native kernel (differences formed directly), compiled from
    # the traced torch kernel (Gram form): over a whole float32 episode they drift apart by 2-3e-5
    tol = 1e-4 if kernels.native_kernel_active() else 1e-5
    (ref, ref_st), (got, got_st) = _run_env(False, mode=mode), _run_env(True, mode=mode)
    assert len(ref) == len(got)
    for r, g in zip(ref[1:], got[1:]):
        obs_r, rew_r, term_r, trunc_r, info_r = r
        obs_g, rew_g, term_g, trunc_g, info_g = g
        assert obs_r.keys() == obs_g.keys() and term_r == term_g and trunc_r == trunc_g
        for a in obs_r:
            np.testing.assert_allclose(obs_g[a], obs_r[a], rtol=tol, atol=tol)
            assert rew_g[a] == pytest.approx(rew_r[a], abs=1e-6)
            assert info_g[a].keys() == info_r[a].keys()
            assert info_g[a]["attackers_alive"] == info_r[a]["attackers_alive"]
            assert info_g[a]["hvu_q"] == pytest.approx(info_r[a]["hvu_q"], abs=tol)
    _assert_close(ref_st, got_st, tol)
    if mode in ("P0", "P3"):
        assert not ref_st.attacker_alive.all()


@pytest.mark.slow
def test_vec_env_compile_matches_eager_across_auto_resets():
    from swarm_env.envs.vec_env import HVUDefenseVecEnv

    outs = []
    for compile in (False, True):
        venv = HVUDefenseVecEnv(4, layout="shared", mode="P0", action_repeat=N_SUB, compile=compile, **HOT)
        venv.seed(5)
        rows = [venv.reset()]
        rng = np.random.default_rng(1)
        with warnings.catch_warnings():  # compiled for real at B = 4: no fallback to eager
            warnings.simplefilter("error", RuntimeWarning)
            for _ in range(25):  # 20 decisions to t_final: crosses the automatic resets
                obs, rew, done, _ = venv.step(rng.uniform(-1, 1, (venv.num_envs, 3)).astype(np.float32))
                rows.append((obs, rew, done))
        outs.append(rows)
    assert compilation._decisions["failed"] is None
    ref, got = outs
    np.testing.assert_allclose(got[0], ref[0])
    for (o_r, r_r, d_r), (o_g, r_g, d_g) in zip(ref[1:], got[1:]):
        np.testing.assert_array_equal(d_g, d_r)
        np.testing.assert_allclose(r_g, r_r, atol=1e-6)
        # float32, fused and reordered by inductor, through 75 physics steps of a close fight: a few
        # observation entries drift by ~6e-5 (measured); the P0 events and rewards above agree exactly
        np.testing.assert_allclose(o_g, o_r, rtol=1e-3, atol=1e-3)
