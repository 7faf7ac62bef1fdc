"""The environments' decision compiled by default: the switches, the fallbacks, the notice and the cache.

All fast: torch.compile is replaced by stand-ins here (the real compilation of the default path is
checked against eager over an episode in test_step_many.py, which shares one compiled key).
"""

from __future__ import annotations

import logging
import os
import time
import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch

from swarm_env import ENV_ID, Simulator, compiled, simulator
from swarm_env.hvu_defense_v0 import parallel_env
from swarm_env.vec_env import HVUDefenseVecEnv

N_SUB = 3
HOT = dict(attacker_distance=4.0, attacker_spread=6.0, defender_radius=3.0, lambda_a=1.0, lambda_d=1.0, t_final=3.0)


@pytest.fixture(autouse=True)
def _fresh(compile_enabled):
    simulator.reset_compiled_decisions()
    yield
    simulator.reset_compiled_decisions()


def _episode(compile=None, mode: str = "P0", **kw) -> list:
    env = parallel_env(mode=mode, action_repeat=N_SUB, compile=compile, **{**HOT, **kw})
    obs, _ = env.reset(seed=9)
    rng = np.random.default_rng(0)
    out = [obs]
    while env.agents:
        out.append(env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents}))
    return out


def _assert_same(ref: list, got: list) -> None:
    assert len(ref) == len(got)
    for r, g in zip(ref[1:], got[1:], strict=True):
        for dr, dg in zip(r, g, strict=True):
            assert dr.keys() == dg.keys()
            for a in dr:
                if isinstance(dr[a], np.ndarray):
                    np.testing.assert_array_equal(dg[a], dr[a])
                else:
                    assert dg[a] == dr[a]


def test_every_face_compiles_by_default_and_the_switches_turn_it_off(monkeypatch):
    assert parallel_env().config.compile is True
    assert gym.make(ENV_ID).unwrapped.config.compile is True
    venvs = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync")
    assert all(e.unwrapped.config.compile for e in venvs.envs)
    # the batched VecEnv amortises the operator overhead already: eager unless asked
    assert HVUDefenseVecEnv(2).config.compile is False and HVUDefenseVecEnv(2, compile=True).config.compile is True
    assert parallel_env(compile=False).config.compile is False
    monkeypatch.setenv("SWARM_NO_COMPILE", "1")
    assert parallel_env().config.compile is False
    assert gym.make(ENV_ID).unwrapped.config.compile is False
    assert HVUDefenseVecEnv(2).config.compile is False


def test_missing_cxx_compiler_falls_back_at_once_with_identical_results(monkeypatch):
    """No C++ compiler (simulated: inductor searches a compiler that does not exist): one warning,
    nothing traced, and the episode is bit for bit the eager one."""
    import torch._inductor.config as inductor_config

    def never(*args, **kwargs):
        raise AssertionError("torch.compile must not be called without a C++ compiler")

    monkeypatch.setattr(torch, "compile", never)
    ref = _episode(compile=False)
    with inductor_config.patch({"cpp.cxx": ("/nonexistent/bin/g++",)}):
        t0 = time.perf_counter()
        with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler"):
            got = _episode()
        assert time.perf_counter() - t0 < 30  # no tracing: about the eager episode's time
        _assert_same(ref, got)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # warned once per process
            _assert_same(ref, _episode())
    assert "no C++ compiler" in simulator._decisions["failed"]


def test_failing_compilation_falls_back_with_identical_results(monkeypatch):
    def broken(*args, **kwargs):
        def fn(*a, **k):
            raise RuntimeError("inductor failed (simulated)")
        return fn

    monkeypatch.setattr(torch, "compile", broken)
    ref = _episode(compile=False)
    with pytest.warns(RuntimeWarning, match="running it eagerly"):
        got = _episode()
    _assert_same(ref, got)


def _pure_compile(calls: list, delay: float = 0.0):
    """A stand-in torch.compile: the pure decision function itself (eager math), slow on its first call."""

    def fake_compile(fn, **kwargs):
        calls.append(fn.__name__)
        first = [True]

        def run(*a):
            if first[0]:
                first[0] = False
                time.sleep(delay)
            return fn(*a)
        return run

    return fake_compile


def test_short_last_decision_runs_eagerly(monkeypatch):
    """t_final = 62 physics steps, action_repeat 3: 20 compiled decisions and an eager one of 2 steps."""
    calls: list = []
    monkeypatch.setattr(torch, "compile", _pure_compile(calls))
    seen = []
    decide = Simulator.decide

    def spy(self, u, n, readout, *, compiled=None):
        seen.append((n, compiled))
        return decide(self, u, n, readout, compiled=compiled)

    monkeypatch.setattr(Simulator, "decide", spy)
    _episode(mode="P2", t_final=3.1)
    assert seen == [(3, True)] * 20 + [(2, False)]
    assert len(calls) == 1  # one function compiled (the cpp_wrapper try succeeded)


def test_slow_compilation_logs_one_notice(monkeypatch, caplog):
    calls: list = []
    monkeypatch.setattr(torch, "compile", _pure_compile(calls, delay=0.5))
    monkeypatch.setitem(compiled._notice, "delay", 0.05)
    monkeypatch.setitem(compiled._notice, "shown", False)
    with caplog.at_level(logging.WARNING, logger="swarm_env"):
        _episode(mode="P2", t_final=0.3)
        _episode(mode="P1", t_final=0.3)  # a second configuration: compiled again, no second notice
    assert len(calls) == 2
    notices = [r for r in caplog.records if r.name == "swarm_env" and "compiling" in r.getMessage()]
    assert len(notices) == 1
    msg = notices[0].getMessage()
    assert "compile=False" in msg and "SWARM_NO_COMPILE" in msg


def test_fast_compilation_logs_nothing(monkeypatch, caplog):
    monkeypatch.setattr(torch, "compile", _pure_compile([]))
    monkeypatch.setitem(compiled._notice, "shown", False)
    with caplog.at_level(logging.WARNING, logger="swarm_env"):
        _episode(mode="P2", t_final=0.3)
    assert not [r for r in caplog.records if r.name == "swarm_env"]


def test_cache_scope_points_torch_at_a_persistent_directory_only_during_compilation(monkeypatch, tmp_path):
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    want = tmp_path / "swarm_env" / "torchinductor"
    assert compiled.compile_cache_dir() == want
    with compiled.cache_scope() as where:
        assert where == want and want.is_dir()
        assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(want)
    assert "TORCHINDUCTOR_CACHE_DIR" not in os.environ  # the user's own compilations keep torch's default
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())  # what torch sets on import: not the user's
    with compiled.cache_scope() as where:
        assert where == want and os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(want)
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == default_cache_dir()
    mine = tmp_path / "mine"
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(mine))
    assert compiled.compile_cache_dir() == mine
    with compiled.cache_scope() as where:
        assert where == mine and os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(mine)
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(mine)


def test_compilation_sees_the_cache_directory(monkeypatch, tmp_path):
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    dirs = []

    def fake_compile(fn, **kwargs):
        dirs.append(os.environ.get("TORCHINDUCTOR_CACHE_DIR"))
        return fn

    monkeypatch.setattr(torch, "compile", fake_compile)
    _episode(mode="P2", t_final=0.3)
    assert dirs == [str(tmp_path / "swarm_env" / "torchinductor")]


def test_compiled_decision_sees_the_same_strides_every_call(monkeypatch):
    """Dynamo guards on strides (size-1 dimensions too): every call gets the first call's strides, so the
    compiled function is not recompiled at the second decision (at B = 1 the reset's evaluation and the
    decision's own outputs are views with other strides)."""
    seen: list = []

    def wider(t):  # the same values as a view of a wider buffer (as inductor's outputs can be)
        if t.dim() == 0 or t.shape[-1] == 0:
            return t
        return torch.cat([t, t.narrow(-1, 0, 1)], -1).narrow(-1, 0, t.shape[-1])

    def fake_compile(fn, **kwargs):
        def run(*a):
            seen.append(tuple(t.stride() for t in a))
            return tuple(wider(t) for t in fn(*a))
        return run

    monkeypatch.setattr(torch, "compile", fake_compile)
    _episode(mode="P2", t_final=0.9)
    assert len(seen) == 6 and len(set(seen)) == 1, set(seen)  # 18 physics steps, 6 decisions
