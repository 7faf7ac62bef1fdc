"""The fused C pair kernel (swarm_env.sim.kernels.native): the torch kernel's results and gradients, its far-row
variant, NaN handling, threads, the build and its fallbacks."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_env import Simulator, load_scenario
from swarm_env.sim import kernels, model
from swarm_env.sim.kernels import native, torch_pairs
from swarm_env.sim.model import Params

D64 = torch.float64
OUTPUTS = ("force", "log_att", "log_def", "log_hvu")

pytestmark = pytest.mark.skipif(not native.available(), reason=f"native kernel: {native.status()}")


def _args(n: int, m: int, b: int, dtype=D64, seed: int = 0, spread: float = 8.0):
    """Every regime in one batch: a clamped attacker pair (inside r_min), an attacker on top of a
    defender, defenders far beyond every cut-off (capped kernels), engagements whose attackers are all
    far from every defender (the far-row variant) beside ones in the fight, weights in (0, 1)."""
    sc = load_scenario("paper_100v25", n_attackers=n, n_defenders=m)
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(b, n, 3, generator=g, dtype=D64) - 0.5) * spread
    s = (torch.rand(b, m, 3, generator=g, dtype=D64) - 0.5) * 2 * spread
    if n > 1:
        x[:, 1] = x[:, 0] + 0.01
    if m > 1 and n > 2:
        s[:, 1] = x[:, 2] + 0.02
    if m > 0:
        s[:, 0] = 40.0
        s[0] += 60.0  # engagement 0: every defender far from every attacker
    h = (torch.rand(b, 3, generator=g, dtype=D64) - 0.5) * spread
    w = [torch.rand(b, k, generator=g, dtype=D64) * 0.8 + 0.1 for k in (n, m, n, m)]
    return Params.from_scenario(sc), *(t.to(dtype) for t in (x, s, h, *w))


def _torch_kernel(p, *args):
    return torch_pairs.forward(p, *args)[0]


def _worst(got, ref) -> float:
    """The largest difference of any output, relative to that output's largest magnitude."""
    worst = 0.0
    for a, b in zip(got, ref):
        if b.numel():
            worst = max(worst, float((a - b).abs().max()) / max(float(b.abs().max()), 1e-300))
    return worst


@pytest.mark.parametrize("n,m", [(30, 8), (1, 1), (7, 0), (9, 17), (100, 25)])
def test_forward_equals_the_torch_kernel_float64(n, m):
    p, *args = _args(n, m, 3)
    assert _worst(native.forward(p, *args), _torch_kernel(p, *args)) <= 1e-12


def test_forward_equals_the_torch_kernel_float32():
    p, *args = _args(40, 10, 4, torch.float32)
    _, *a64 = _args(40, 10, 4, D64)
    ref = _torch_kernel(p, *a64)
    # against float64: the native float32 kernel forms x_i - y_j directly (no Gram form)
    got = [t.double() for t in native.forward(p, *args)]
    assert _worst(got, ref) <= 2e-5
    assert all(t.dtype == torch.float32 for t in native.forward(p, *args))


def test_far_rows_equal_the_full_computation():
    """Engagement 0 runs every row in the far variant (Phi = erfc(cap) and Phi' = 0 written in, no
    erfc evaluated); it equals the torch kernel, which evaluates every erfc."""
    p, *args = _args(20, 6, 2)
    assert _worst(native.forward(p, *args), _torch_kernel(p, *args)) <= 1e-12
    x, s = args[0][0], args[1][0]
    r2 = ((x[:, None] - s[None]) ** 2).sum(-1)
    assert float(r2.min()) * min(p.kernel_a, p.kernel_d) > model.ERFC_CAP[D64]  # really all far


@pytest.mark.parametrize("dtype,tol", [(D64, 1e-10), (torch.float32, 2e-4)])
def test_gradients_equal_the_hand_written_torch_backward(dtype, tol):
    p, *args = _args(30, 8, 3, dtype)
    grads = []
    for fn in (native.PairKernel.apply, torch_pairs.PairKernel.apply):
        xs = [a.clone().requires_grad_(True) for a in args]
        out = fn(p, *xs)
        g = torch.Generator().manual_seed(1)
        loss = sum((o * torch.randn(o.shape, generator=g, dtype=dtype)).sum() for o in out)
        grads.append(torch.autograd.grad(loss, xs))
    for a, b in zip(*grads):
        assert torch.allclose(a, b, rtol=tol, atol=tol * float(b.abs().max())), float((a - b).abs().max())


def test_gradcheck():
    p, *args = _args(6, 3, 2)
    xs = tuple(a.clone().requires_grad_(True) for a in args)
    assert torch.autograd.gradcheck(lambda *a: native.PairKernel.apply(p, *a), xs)


def test_unused_outputs_and_inputs_without_grad():
    p, *args = _args(10, 4, 2)
    x = args[0].clone().requires_grad_(True)
    force, *_ = native.PairKernel.apply(p, x, *args[1:])
    (gx,) = torch.autograd.grad(force.sum(), [x])  # the log outputs get no gradient: zeros
    xs = [x.detach().clone().requires_grad_(True), *args[1:]]
    ref = torch.autograd.grad(torch_pairs.PairKernel.apply(p, *xs)[0].sum(), [xs[0]])[0]
    assert torch.allclose(gx, ref, rtol=1e-10, atol=1e-10)


def test_nan_inputs_give_nan_for_their_engagement_only():
    p, *args = _args(12, 4, 3)
    args[0][1, 3, 0] = float("nan")
    args[5][2, 0] = float("inf")
    out = native.forward(p, *args)
    clean = native.forward(p, *(a[:1] for a in args))
    for o, c in zip(out, clean):
        assert torch.isnan(o[1]).all() and torch.isnan(o[2]).all()
        assert torch.equal(o[:1], c)
    xs = [a.clone().requires_grad_(True) for a in args]
    grads = torch.autograd.grad(sum(o.sum() for o in native.PairKernel.apply(p, *xs)), xs, allow_unused=True)
    assert all(torch.isnan(g[1]).all() and torch.isfinite(g[0]).all() for g in grads)


def test_threads_and_batch_split_do_not_change_a_bit(monkeypatch):
    p, *args = _args(16, 5, 9)
    monkeypatch.setattr(native, "_PAIRS_PER_THREAD", 1)
    old = torch.get_num_threads()
    try:
        outs = []
        for t in (1, 2, 3):
            torch.set_num_threads(t)
            outs.append(native.forward(p, *args))
    finally:
        torch.set_num_threads(old)
    for o in outs[1:]:
        assert all(torch.equal(a, b) for a, b in zip(o, outs[0]))
    one = [native.forward(p, *(a[k : k + 1] for a in args)) for k in range(9)]
    for f, whole in enumerate(outs[0]):
        assert torch.equal(torch.cat([o[f] for o in one]), whole)


def test_expanded_and_strided_inputs():
    p, *args = _args(10, 4, 1)
    wide = [a.expand(3, *a.shape[1:]) for a in args]  # stride 0 on the batch
    got = native.forward(p, *wide)
    ref = native.forward(p, *(a.contiguous() for a in wide))
    assert all(torch.equal(a, b) for a, b in zip(got, ref))


@settings(max_examples=25, deadline=None)
@given(n=st.integers(1, 20), m=st.integers(0, 12), b=st.integers(1, 3), seed=st.integers(0, 10_000),
       spread=st.floats(0.5, 60.0))
def test_agrees_with_the_torch_kernel_everywhere(n, m, b, seed, spread):
    p, *args = _args(n, m, b, seed=seed, spread=spread)
    assert _worst(native.forward(p, *args), _torch_kernel(p, *args)) <= 1e-11


def test_simulator_rollouts_equal_with_either_kernel():
    sc = load_scenario("small_20v5", t_final=6.0)
    outs = []
    for on in (True, False):
        old = kernels.use_native_kernel(on)
        try:
            assert kernels.native_kernel_active() is on
            outs.append(Simulator(sc, 3, seed=2, dtype=D64, mode="P2").rollout(reset=True, record_positions=True))
        finally:
            kernels.use_native_kernel(old)
    for f in ("attacker_pos", "attacker_q", "defender_q", "hvu_q"):
        assert torch.allclose(getattr(outs[0], f), getattr(outs[1], f), rtol=1e-10, atol=1e-12), f


def test_loading_leaves_denormals_alone():
    """No flush-to-zero for the process (a -ffast-math link would add crtfastmath.o)."""
    assert native.available()
    tiny = np.float32(1e-38) / np.float32(100.0)
    assert tiny > 0
    assert float(torch.tensor(1e-38, dtype=torch.float32) / 100) > 0


def _run(code: str, **env) -> subprocess.CompletedProcess:
    full = {**os.environ, **env}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=full, capture_output=True, text=True,
                          timeout=300)


def test_build_is_cached_and_keyed_by_its_inputs(tmp_path):
    code = """
        import os
        from swarm_env.sim.kernels import native
        path = native.build()
        print(path, os.path.getmtime(path), native.status())
    """
    first = _run(code, SWARM_NATIVE_CACHE=str(tmp_path))
    assert first.returncode == 0, first.stderr
    second = _run(code, SWARM_NATIVE_CACHE=str(tmp_path))
    assert first.stdout == second.stdout  # the same file, not rebuilt
    assert first.stdout.split()[0].startswith(str(tmp_path)) and first.stdout.strip().endswith("in use")
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no partial files left


def test_without_a_compiler_the_torch_kernel_runs_and_says_why(tmp_path):
    code = """
        import torch
        from swarm_env import Simulator, load_scenario
        from swarm_env.sim import kernels
        from swarm_env.sim.kernels import native
        sim = Simulator(load_scenario("small_20v5", t_final=1.0), 2, seed=0)
        h = sim.rollout(reset=True)
        print(native.available(), kernels.native_kernel_active(), "|", native.status())
    """
    r = _run(code, CC="/nonexistent/cc", SWARM_NATIVE_CACHE=str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("False False |") and "failed to build" in r.stdout
    assert "native pair kernel is unavailable" in r.stderr  # one logged warning naming the switch
    off = _run(code, SWARM_NO_NATIVE="1", SWARM_NATIVE_CACHE=str(tmp_path))
    assert off.stdout.startswith("False False |") and "SWARM_NO_NATIVE" in off.stdout
    assert list(tmp_path.iterdir()) == []  # nothing was built


@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
def test_a_compiler_here_means_the_kernel_is_in_use():
    assert native.status() == "in use"
    assert kernels.native_kernel_active(torch.empty(0)) and kernels.native_kernel_active(torch.empty(0, dtype=D64))
    assert not kernels.native_kernel_active(torch.empty(0, dtype=torch.float16))


def test_an_unusable_cache_folder_builds_under_the_temp_directory(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")  # the cache cannot be created below a file (not even by root)
    r = _run("from swarm_env.sim.kernels import native; print(native.build(), native.status())",
             SWARM_NATIVE_CACHE=str(blocker / "cache"))
    assert r.returncode == 0, r.stderr
    assert "swarm_env-native-" in r.stdout and r.stdout.strip().endswith("in use")


def test_a_background_build_returns_at_once_and_switches_when_built(tmp_path):
    """build_in_background(True) with an empty cache: the first use answers at once (the torch kernel
    runs), a builder process builds the library, and the first use after it loads it; a second
    process finds it built (no builder)."""
    code = """
        import time
        from swarm_env.sim.kernels import native
        native.build_in_background(True)
        t0 = time.perf_counter(); first = native.available(); took = time.perf_counter() - t0
        status = native.status()
        assert native._PAIRS.wait(timeout=240)
        print(first, took < 1.0, status, "|", native.available(), native.status(), native._PAIRS._builder is not None)
    """
    r = _run(code, SWARM_NATIVE_CACHE=str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert r.stdout.split("|")[0].split() == ["False", "True", "being", "built", "in", "the", "background"]
    assert r.stdout.split("|")[1].split() == ["True", "in", "use", "True"]
    assert len(list(tmp_path.glob("pairs-*.so"))) == 1 and [p for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    again = _run(code.replace("is not None", "is None"), SWARM_NATIVE_CACHE=str(tmp_path))
    assert again.returncode == 0, again.stderr
    assert again.stdout.split() == ["True", "True", "in", "use", "|", "True", "in", "use", "True"]


def test_a_failed_background_build_runs_the_torch_kernel_and_says_why(tmp_path):
    code = """
        from swarm_env.sim.kernels import native
        native.build_in_background(True)
        assert not native.available()
        assert native._PAIRS.wait(timeout=120)
        print(native.available(), "|", native.status())
    """
    r = _run(code, CC="false", SWARM_NATIVE_CACHE=str(tmp_path))
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("False |") and "failed to build" in r.stdout
    assert "native pair kernel is unavailable" in r.stderr
    assert list(tmp_path.glob("*.so")) == []


def test_an_environment_builds_missing_libraries_in_the_background(monkeypatch):
    """The environments turn the background policy on (their first step never waits for a C
    compiler), unless SWARM_COMPILE_WAIT=1 asks to wait."""
    from swarm_env.envs.hvu_defense_v0 import parallel_env

    monkeypatch.setenv("SWARM_COMPILE_WAIT", "1")
    parallel_env(scenario="small_20v5")
    assert native.build_in_background(False) is False
    monkeypatch.delenv("SWARM_COMPILE_WAIT")
    parallel_env(scenario="small_20v5")
    assert native.build_in_background(False) is True
