"""The torch.compile wrapper of the all-pairs kernel: fallback (fast) and real compilation (slow)."""

from __future__ import annotations

import pytest
import torch

from swarm_env import Simulator, load_scenario
from swarm_env.sim import kernels
from swarm_env.sim.kernels import compiled, evaluate, evaluate_all_pairs
from swarm_env.sim.model import Params

D64 = torch.float64


def _args(n=30, m=8, b=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = Params.from_scenario(load_scenario("small_20v5"))
    x = (torch.rand(b, n, 3, generator=g, dtype=D64) - 0.5) * 8
    s = (torch.rand(b, m, 3, generator=g, dtype=D64) - 0.5) * 10
    h = torch.zeros(b, 3, dtype=D64)
    w = [torch.rand(b, k, generator=g, dtype=D64) for k in (n, m, n, m)]
    return (p, x, s, h, *w)


@pytest.fixture(autouse=True)
def _fresh(compile_enabled):
    compiled.reset_compiled()
    yield
    compiled.reset_compiled()


def _same(a, b):
    return all(torch.equal(getattr(a, f), getattr(b, f)) for f in ("force", "log_att", "log_def", "log_hvu"))


def test_falls_back_to_eager_with_one_warning_when_compile_fails(monkeypatch):
    def broken(*args, **kwargs):
        def fn(*a, **k):
            raise RuntimeError("no C++ compiler (simulated)")
        return fn

    monkeypatch.setattr(torch, "compile", broken)
    args = _args()
    with pytest.warns(RuntimeWarning, match="running it eagerly"):
        got = kernels.compiled_all_pairs(*args)
    assert _same(got, evaluate_all_pairs(*args))  # bit-identical: it is the eager kernel
    assert not compiled.compile_available()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        kernels.compiled_all_pairs(*args)


def test_environment_switch_disables_compilation(monkeypatch):
    monkeypatch.setenv("SWARM_NO_COMPILE", "1")
    assert not compiled.compile_available()
    args = _args()
    with pytest.warns(RuntimeWarning, match="SWARM_NO_COMPILE"):
        got = evaluate(*args, compile=True)
    assert _same(got, evaluate_all_pairs(*args))


def test_simulator_with_compile_kernel_falls_back_identically(monkeypatch):
    monkeypatch.setenv("SWARM_NO_COMPILE", "1")
    sc = load_scenario("small_20v5", t_final=0.5)
    ref = Simulator(sc, 2, seed=3, dtype=D64).rollout(reset=True)
    with pytest.warns(RuntimeWarning):
        got = Simulator(sc.replace(compile_kernel=True), 2, seed=3, dtype=D64).rollout(reset=True)
    assert torch.equal(ref.hvu_q, got.hvu_q) and torch.equal(ref.attacker_q, got.attacker_q)


def test_compile_kernel_is_off_by_default():
    assert load_scenario("paper_100v25").compile_kernel is False


@pytest.mark.slow
def test_compiled_kernel_agrees_with_eager_and_differentiates():
    args = _args(n=40, m=10, b=2)
    p, x, s, h, *w = args
    ref = evaluate_all_pairs(*args)
    got = kernels.compiled_all_pairs(*args)
    assert compiled._state["failed"] is None, compiled._state["failed"]
    assert compiled.compile_seconds() > 0
    for f in ("force", "log_att", "log_def", "log_hvu"):
        assert torch.allclose(getattr(got, f), getattr(ref, f), rtol=1e-10, atol=1e-12)
    xs = [x.clone().requires_grad_(True), s.clone().requires_grad_(True)]
    grads = []
    for fn in (evaluate_all_pairs, kernels.compiled_all_pairs):
        ev = fn(p, xs[0], xs[1], h, *w)
        grads.append(torch.autograd.grad(ev.force.sum() + ev.log_def.sum() + ev.log_hvu.sum(), xs))
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-10)
