"""The environments' decision compiled by default: the switches, the fallbacks, the notice and the cache.

The environments' decision runs from an ahead-of-time package (built once per configuration into the
cache, loaded by later processes); the torch.compile path behind it (no readout, gradients, a package
that cannot be built) is tested with stand-ins for torch.compile and with packages turned off. One
real check in the default run: a second process loads the package of the key that test_step_many.py
compiles (no Dynamo) and reproduces this process's compiled episode exactly; building a package from
an empty cache is the slow test.

The first compiled decision of a configuration with no package never waits for the build: it runs
eagerly while a background process builds the package (the tests here wait, SWARM_COMPILE_WAIT=1
from the ``compile_enabled`` fixture, except those of the background build, with a stand-in builder;
a real background build from an empty cache is a slow test).
"""

from __future__ import annotations

import functools
import json
import logging
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from swarm_env import ENV_ID, Simulator, files
from swarm_env.envs.hvu_defense_v0 import parallel_env
from swarm_env.envs.vec_env import HVUDefenseVecEnv
from swarm_env.sim import compilation, kernels

N_SUB = 3
HOT = dict(attacker_distance=4.0, attacker_spread=6.0, defender_radius=3.0, lambda_a=1.0, lambda_d=1.0, t_final=3.0)


@pytest.fixture(autouse=True)
def _fresh(compile_enabled, monkeypatch):
    # the stand-ins of torch.compile run the pure (torch-step) decision and the comparisons with the
    # eager episode are bit for bit: the eager episode on the torch step too (the native step agrees
    # with it to float rounding: test_native_step.py)
    monkeypatch.setitem(kernels.native_step._ENABLED, "on", False)
    compilation.reset_compiled_decisions()
    yield
    compilation.reset_compiled_decisions()


@pytest.fixture
def empty_cache(monkeypatch, tmp_path):
    """Compile caches (and packages) in an empty directory: nothing from earlier runs is found."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    return tmp_path / "inductor"


@pytest.fixture
def no_packages(monkeypatch):
    """The torch.compile path only (ahead-of-time packages off), for the stand-ins of torch.compile."""
    monkeypatch.setitem(compilation._aot, "enabled", False)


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


def test_missing_cxx_compiler_falls_back_at_once_with_identical_results(monkeypatch, empty_cache):
    """No C++ compiler (simulated: inductor searches a compiler that does not exist) and no package
    in the cache: one warning, nothing traced or built, and the episode is bit for bit the eager one."""
    import torch._inductor.config as inductor_config

    def never(*args, **kwargs):
        raise AssertionError("torch.compile must not be called without a C++ compiler")

    monkeypatch.setattr(torch, "compile", never)
    monkeypatch.setattr(compilation, "build_aot_package", never)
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
    assert "no C++ compiler" in compilation._decisions["failed"]


def test_failing_compilation_falls_back_with_identical_results(monkeypatch, empty_cache, caplog):
    """The package cannot be built and torch.compile fails: one logged notice, one warning, eager results."""
    def broken(*args, **kwargs):
        def fn(*a, **k):
            raise RuntimeError("inductor failed (simulated)")
        return fn

    def no_package(fn, args, path):
        raise RuntimeError("export failed (simulated)")

    monkeypatch.setattr(torch, "compile", broken)
    monkeypatch.setattr(compilation, "build_aot_package", no_package)
    ref = _episode(compile=False)
    with caplog.at_level(logging.WARNING, logger="swarm_env"), pytest.warns(RuntimeWarning, match="running it eagerly"):
        got = _episode()
    _assert_same(ref, got)
    notices = [r.getMessage() for r in caplog.records if "ahead-of-time" in r.getMessage()]
    assert len(notices) == 1 and "export failed (simulated)" in notices[0]


def test_failing_package_build_falls_back_to_torch_compile(monkeypatch, empty_cache, caplog):
    """A package that cannot be built: torch.compile instead (no warning), the same results."""
    calls: list = []
    monkeypatch.setattr(torch, "compile", _pure_compile(calls))

    def no_package(fn, args, path):
        raise RuntimeError("AOT compile failed (simulated)")

    monkeypatch.setattr(compilation, "build_aot_package", no_package)
    ref = _episode(compile=False, mode="P2")
    with caplog.at_level(logging.WARNING, logger="swarm_env"), warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        got = _episode(mode="P2")
        got2 = _episode(mode="P2")  # the same key: nothing built or compiled again
    _assert_same(ref, got)
    _assert_same(ref, got2)
    assert calls and len(calls) == 1 and compilation._decisions["failed"] is None
    assert len([r for r in caplog.records if "ahead-of-time" in r.getMessage()]) == 1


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


def test_short_last_decision_runs_eagerly(monkeypatch, no_packages):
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


def test_slow_compilation_logs_one_notice(monkeypatch, caplog, no_packages):
    calls: list = []
    monkeypatch.setattr(torch, "compile", _pure_compile(calls, delay=0.5))
    monkeypatch.setitem(compilation._notice, "delay", 0.05)
    monkeypatch.setitem(compilation._notice, "shown", False)
    with caplog.at_level(logging.WARNING, logger="swarm_env"):
        _episode(mode="P2", t_final=0.3)
        _episode(mode="P1", t_final=0.3)  # a second configuration: compiled again, no second notice
    assert len(calls) == 2
    notices = [r for r in caplog.records if r.name == "swarm_env" and "compiling" in r.getMessage()]
    assert len(notices) == 1
    msg = notices[0].getMessage()
    assert "compile=False" in msg and "SWARM_NO_COMPILE" in msg


def test_fast_compilation_logs_nothing(monkeypatch, caplog, no_packages):
    monkeypatch.setattr(torch, "compile", _pure_compile([]))
    monkeypatch.setitem(compilation._notice, "shown", False)
    with caplog.at_level(logging.WARNING, logger="swarm_env"):
        _episode(mode="P2", t_final=0.3)
    assert not [r for r in caplog.records if r.name == "swarm_env"]


def test_cache_scope_points_torch_at_a_persistent_directory_only_during_compilation(monkeypatch, tmp_path):
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    want = tmp_path / "swarm_env" / "torchinductor"
    assert compilation.compile_cache_dir() == want
    with compilation.cache_scope() as where:
        assert where == want and want.is_dir()
        assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(want)
    assert "TORCHINDUCTOR_CACHE_DIR" not in os.environ  # the user's own compilations keep torch's default
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())  # what torch sets on import: not the user's
    with compilation.cache_scope() as where:
        assert where == want and os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(want)
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == default_cache_dir()
    mine = tmp_path / "mine"
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(mine))
    assert compilation.compile_cache_dir() == mine
    with compilation.cache_scope() as where:
        assert where == mine and os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(mine)
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(mine)


def test_compilation_sees_the_cache_directory(monkeypatch, tmp_path):
    """The package build and torch.compile both run with torch's caches in ours; the package goes there too."""
    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    dirs, paths = [], []

    def fake_compile(fn, **kwargs):
        dirs.append(("compile", os.environ.get("TORCHINDUCTOR_CACHE_DIR")))
        return fn

    def no_package(fn, args, path):
        dirs.append(("package", os.environ.get("TORCHINDUCTOR_CACHE_DIR")))
        paths.append(path)
        raise RuntimeError("not built (simulated)")

    monkeypatch.setattr(torch, "compile", fake_compile)
    monkeypatch.setattr(compilation, "build_aot_package", no_package)
    _episode(mode="P2", t_final=0.3)
    want = str(tmp_path / "swarm_env" / "torchinductor")
    assert dirs == [("package", want), ("compile", want)]
    assert paths[0].parent == Path(want) / "aot" and paths[0].suffix == ".pt2"


def test_compiled_decision_sees_the_same_strides_every_call(monkeypatch, no_packages):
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


# -- ahead-of-time packages ---------------------------------------------------------------------------
_CHILD = r"""
import json, sys
import numpy as np, torch
torch.set_num_threads(2)  # not the suite's 1 (conftest): one package serves every thread count
from swarm_env.sim import compilation
from swarm_env.envs.hvu_defense_v0 import parallel_env
env = parallel_env(mode=sys.argv[1], action_repeat=int(sys.argv[2]), **json.loads(sys.argv[3]))
env.reset(seed=9)
rng = np.random.default_rng(0)
steps = []
while env.agents:
    obs, rew, term, trunc, _ = env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents})
    steps.append({"obs": {a: v.tolist() for a, v in obs.items()}, "rew": {a: float(v) for a, v in rew.items()},
                  "term": {a: bool(v) for a, v in term.items()}, "trunc": {a: bool(v) for a, v in trunc.items()}})
d = compilation._decisions
print(json.dumps({"steps": steps, "loaded": d["loaded"], "built": d["built"], "failed": d["failed"],
                  "dynamo": "torch._dynamo" in sys.modules}))
"""


def _child_episode(mode: str) -> dict:
    """The episode of :func:`_episode` (default compile) in a fresh process, with what served its decisions."""
    env = {k: v for k, v in os.environ.items() if k != "SWARM_NO_COMPILE"}
    run = subprocess.run([sys.executable, "-c", _CHILD, mode, str(N_SUB), json.dumps(HOT)], env=env,
                         capture_output=True, text=True, timeout=600, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.splitlines()[-1])


def _assert_close_episodes(ref: list, got: list, tol: float = 1e-5) -> None:
    """Compiled against eager: observations to float rounding (``tol``), rewards to 1e-6, flags exactly."""
    assert len(ref) == len(got)
    for (obs_r, rew_r, term_r, trunc_r, info_r), (obs_g, rew_g, term_g, trunc_g, info_g) in zip(ref[1:], got[1:]):
        assert obs_r.keys() == obs_g.keys() and term_r == term_g and trunc_r == trunc_g
        for a in obs_r:
            np.testing.assert_allclose(obs_g[a], obs_r[a], rtol=tol, atol=tol)
            assert rew_g[a] == pytest.approx(rew_r[a], abs=1e-6)
            assert info_g[a]["attackers_alive"] == info_r[a]["attackers_alive"]


def _check_second_process_loads_the_package(mode: str, tol: float = 1e-5) -> int:
    """This process's compiled episode (from a package, loaded or built here) agrees with eager; a fresh
    process loads that package, never imports Dynamo, and reproduces the episode bit for bit.
    Returns the packages built here."""
    ref = _episode(compile=False, mode=mode)
    got = _episode(mode=mode)
    d = compilation._decisions
    assert d["failed"] is None and d["loaded"] + d["built"] == 1, d
    _assert_close_episodes(ref, got, tol)
    child = _child_episode(mode)
    assert child["failed"] is None and (child["loaded"], child["built"]) == (1, 0), child
    assert not child["dynamo"], "loading a package must not need Dynamo"
    assert len(child["steps"]) == len(got) - 1
    for step, (obs, rew, term, trunc, _) in zip(child["steps"], got[1:], strict=True):
        assert step["obs"].keys() == obs.keys() and step["term"] == term and step["trunc"] == trunc
        for a in obs:
            np.testing.assert_array_equal(np.asarray(step["obs"][a], dtype=np.float32), obs[a])
            assert step["rew"][a] == rew[a]
    return d["built"]


# a cold ahead-of-time build in a subprocess (85 s on 2 cores at load 1): behind the slow marker, like the
# real background-build test; the switch itself is tested with a stand-in builder in the default run
@pytest.mark.slow
def test_a_second_process_loads_the_package_and_reproduces_the_episode():
    """The key of test_step_many.py's compiled tests (P0, B = 1, 3 steps, the defenders' readout), in
    the user's cache: built by the first run of the suite on a machine, loaded ever after."""
    _check_second_process_loads_the_package("P0")


@pytest.mark.slow
def test_a_package_is_built_from_an_empty_cache_and_then_loaded(empty_cache):
    # P3 to its end: float32 rounding grows to 2e-5 in the last three decisions of this close fight
    # (measured, the same with torch.compile: the same inductor kernels)
    assert _check_second_process_loads_the_package("P3", tol=1e-4) == 1
    assert len(list((empty_cache / "aot").glob("decision-*.pt2"))) == 1


def test_package_key_covers_what_the_compiled_code_depends_on(monkeypatch, tmp_path, empty_cache):
    base = compilation.aot_package_path("decision")
    assert base == compilation.aot_package_path("decision") and base.parent == empty_cache / "aot"
    assert compilation.aot_package_path("decision 2") != base
    src = tmp_path / "readout.py"
    src.write_text("a = 1\n")
    with_src = compilation.aot_package_path("decision", [src])
    src.write_text("a = 2\n")
    assert compilation.aot_package_path("decision", [src]) not in (with_src, base)
    threads = torch.get_num_threads()
    try:
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            # packages are built for one thread (build_aot_package): one package for every thread count
            assert compilation.aot_package_path("decision") == base
    finally:
        torch.set_num_threads(threads)
    with monkeypatch.context() as m:
        m.setitem(compilation._aot, "sources", "edited")  # any module of the package edited
        assert compilation.aot_package_path("decision") != base
    with monkeypatch.context() as m:
        m.setattr(torch, "__version__", "0.0.0")
        assert compilation.aot_package_path("decision") != base
    with monkeypatch.context() as m:
        m.setitem(compilation._aot, "enabled", False)
        assert compilation.aot_package_path("decision") is None


def test_package_key_of_a_decision(empty_cache):
    from swarm_env.envs.episode import EngagementCore, make_config

    def path(mode="P2", batch=1, n=N_SUB, view="defenders", **kw):
        core = EngagementCore(make_config(mode=mode, action_repeat=n, **{**HOT, **kw}), batch_size=batch, seed=0)
        return compilation._package_path(core.sim._decision_spec(n, core.readout(view)))

    base = path()
    assert base is not None and base == path()
    others = [path(mode="P0"), path(batch=2), path(n=2), path(view="global"), path(lambda_a=1.5),
              path(shaping_attackers=0.5)]
    assert len({base, *others}) == 1 + len(others)
    sim = Simulator("small_20v5", 1, seed=0)
    assert compilation._package_path(sim._decision_spec(N_SUB, None)) is None  # step_many: torch.compile

    class NotFrozen:
        def __call__(self, before, after):
            return (after.hvu_q,)

    assert compilation._package_path(sim._decision_spec(N_SUB, NotFrozen())) is None  # its repr does not identify it


def test_packages_load_only_from_files_of_this_user_that_nobody_else_can_write(tmp_path):
    d = tmp_path / "aot"
    d.mkdir()
    os.chmod(d, 0o700)
    f = d / "decision-x.pt2"
    f.write_bytes(b"not a package")
    os.chmod(f, 0o600)
    assert files.trusted_file(f)
    for mode in (0o620, 0o602, 0o666):
        os.chmod(f, mode)
        assert not files.trusted_file(f), oct(mode)
    os.chmod(f, 0o600)
    link = d / "decision-link.pt2"
    link.symlink_to(f)
    assert not files.trusted_file(link)
    os.chmod(d, 0o777)
    assert not files.trusted_file(f)
    os.chmod(d, 0o700)
    if hasattr(os, "getuid") and os.getuid() == 0:  # another owner (only root can give a file away)
        os.chown(f, 65534, -1)
        assert not files.trusted_file(f)
        os.chown(f, 0, -1)
    os.chmod(f, 0o602)
    assert compilation.load_aot_package(f, []) is None and f.exists()  # refused, left alone
    os.chmod(f, 0o600)
    assert compilation.load_aot_package(f, []) is None and not f.exists()  # unreadable: removed, to be rebuilt


def test_a_package_runs_only_on_arguments_like_its_example():
    class Loader:
        calls = 0

        def run(self, args):
            Loader.calls += 1
            assert all(a.is_contiguous() for a in args)  # the layout the package's code reads
            return [a + 1 for a in args]

    x, k = torch.zeros(2, 3), torch.zeros(2, dtype=torch.int64)
    runner = compilation.AotRunner(Loader(), compilation.AotRunner.signature_of([x, k]))
    out = runner(torch.ones(2, 3), k)
    assert isinstance(out, tuple) and torch.equal(out[0], torch.full((2, 3), 2.0)) and Loader.calls == 1
    out = runner(torch.arange(6.0).reshape(3, 2).t(), k)  # not contiguous: copied
    assert torch.equal(out[0], torch.arange(6.0).reshape(3, 2).t() + 1) and Loader.calls == 2
    for bad in ([torch.zeros(3, 3), k], [x.double(), k], [x, k.int()], [x], [x, k, k]):
        with pytest.raises(ValueError, match="signature"):
            runner(*bad)
    assert Loader.calls == 2


def test_torchs_default_cache_dir_is_recognised_without_importing_inductor(monkeypatch):
    """A child process inherits torch's default in TORCHINDUCTOR_CACHE_DIR (torch sets it when it
    compiles); telling it from a user's choice must not import inductor (seconds) before loading a package."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    monkeypatch.delitem(sys.modules, "torch._inductor.runtime.cache_dir_utils")
    assert compilation._torch_default_cache_dir() == default_cache_dir()
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())
    assert compilation._user_cache_dir() is None


def test_no_package_is_stored_from_sources_edited_since_import(monkeypatch, empty_cache):
    """The key hashes the package's sources as imported; code edited on disk since is not this
    process's code, so nothing is built under the new sources' key (torch.compile runs instead)."""
    monkeypatch.setattr(compilation, "_read_sources_digest", lambda: "edited on disk")
    path = empty_cache / "aot" / "decision-x.pt2"
    with pytest.raises(RuntimeError, match="changed on disk"):
        compilation.build_aot_package(lambda x: (x + 1,), [torch.zeros(2)], path)
    assert not path.exists() and list(path.parent.iterdir()) == []


# -- background builds -------------------------------------------------------------------------------
@pytest.fixture
def background(monkeypatch, tmp_path):
    """Background builds on (SWARM_COMPILE_WAIT removed), the temp directory a fresh folder (to see
    what is left in it) and the packages in an empty cache."""
    monkeypatch.delenv("SWARM_COMPILE_WAIT", raising=False)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(tmp))
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    monkeypatch.setitem(compilation._background, "poll", 0.0)
    return tmp


# a stand-in builder: the job's arguments as the real one; writes a marker as "the package" after a moment
_FAKE_BUILDER = r"""
import os, shutil, sys, time
job, lock, package = sys.argv[1:4]
try:
    assert os.environ["TMPDIR"] == job and os.path.isfile(os.path.join(job, "job.json"))
    time.sleep(float(os.environ.get("FAKE_BUILD_SECONDS", "0.3")))
    if os.environ.get("FAKE_BUILD_FAIL"):
        print("the compiler exploded (simulated)")
        sys.exit(1)
    with open(package + ".part", "wb") as f:
        f.write(b"fake package")
    os.chmod(package + ".part", 0o600)
    os.replace(package + ".part", package)
finally:
    shutil.rmtree(job, ignore_errors=True)
"""


def _fake_loader(calls: list):
    """A stand-in for load_aot_package: the marker file "loads" as the pure decision function (eager math)."""
    real = compilation.load_aot_package

    def load(path, args):
        if not path.exists() or path.read_bytes() != b"fake package":
            return real(path, args)

        class Loader:
            def run(self, a):
                calls.append(path.name)
                return list(_fake_loader.fn[path](*a))

        return compilation.AotRunner(Loader(), compilation.AotRunner.signature_of(args))

    return load


_fake_loader.fn = {}


def _install_fake_builds(monkeypatch, calls: list) -> None:
    monkeypatch.setattr(compilation, "_BUILDER", _FAKE_BUILDER)
    monkeypatch.setattr(compilation, "load_aot_package", _fake_loader(calls))
    real_start = compilation._start_background_build

    def start(spec, path, args, make):  # remember the pure function of the package the stand-in "builds"
        _fake_loader.fn[path] = make()
        return real_start(spec, path, args, make)

    monkeypatch.setattr(compilation, "_start_background_build", start)


def test_the_default_env_steps_eagerly_at_once_and_switches_when_the_package_is_built(monkeypatch, background,
                                                                                      caplog):
    """No package: the first decision runs eagerly at once (no build in this process, no torch.compile), one
    notice, a builder process started; once it has written the package the next decision runs from it,
    and the episode agrees with the eager one. The builder's temp directory is gone afterwards."""
    calls: list = []
    _install_fake_builds(monkeypatch, calls)

    def never(*args, **kwargs):
        raise AssertionError("nothing may be built or compiled in the stepping process")

    monkeypatch.setattr(torch, "compile", never)
    monkeypatch.setattr(compilation, "build_aot_package", never)
    monkeypatch.setenv("FAKE_BUILD_SECONDS", "1.0")
    ref = _episode(compile=False, mode="P2")
    env = parallel_env(mode="P2", action_repeat=N_SUB, **HOT)
    obs, _ = env.reset(seed=9)
    rng = np.random.default_rng(0)
    got = [obs]
    with caplog.at_level(logging.WARNING, logger="swarm_env"):
        t0 = time.perf_counter()
        got.append(env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents}))
        first = time.perf_counter() - t0
        assert not calls and len(compilation._decisions["builds"]) == 1  # eager, a build running
        assert first < 5.0  # an eager decision and a process start, whatever the load (about 0.05 s)
        assert compilation.wait_for_packages(timeout=60)
        while env.agents:
            got.append(env.step({a: rng.uniform(-1, 1, 3).astype(np.float32) for a in env.agents}))
    assert calls and compilation._decisions["switched"] == 1 and not compilation._decisions["builds"]
    assert len(calls) == len(got) - 2  # every decision after the first from the package
    notices = [r.getMessage() for r in caplog.records if "background" in r.getMessage()]
    assert len(notices) == 1 and "stepping eagerly" in notices[0] and "swarm warmup" in notices[0], notices
    _assert_close_episodes(ref, got, tol=1e-4)
    assert list(background.iterdir()) == []  # the builder's private temp directory removed
    aot = Path(os.environ["TORCHINDUCTOR_CACHE_DIR"]) / "aot"
    assert [p.name for p in aot.glob("*.log")] == [], "the build's log is removed once it is used"


def test_every_face_says_once_per_configuration_what_it_is_doing(monkeypatch, background, caplog):
    calls: list = []
    _install_fake_builds(monkeypatch, calls)
    monkeypatch.setenv("FAKE_BUILD_SECONDS", "30")  # still building while the test runs
    with caplog.at_level(logging.WARNING, logger="swarm_env"):
        for make_env in (lambda: parallel_env(mode="P2", **HOT), lambda: parallel_env(mode="P2", **HOT),
                         lambda: gym.make(ENV_ID, mode="P2", **HOT)):
            env = make_env()
            env.reset(seed=0)
            if isinstance(env, gym.Env):
                env.step(np.zeros(env.action_space.shape, np.float32))
            else:
                env.step({a: np.zeros(3, np.float32) for a in env.agents})
        aec = __import__("swarm_env.envs.hvu_defense_v0", fromlist=["env"]).env(mode="P1", **HOT)
        aec.reset(seed=0)
        for _ in aec.agents[:]:
            aec.step(np.zeros(3, np.float32))
    notices = [r.getMessage() for r in caplog.records if "stepping eagerly" in r.getMessage()]
    # the ParallelEnv (the second one of the same configuration says nothing), the Gymnasium env, the AEC view
    assert len(notices) == 3, notices
    assert "defenders view" in notices[0] and "global view" in notices[1] and "P1" in notices[2]
    assert not calls
    for build in compilation._decisions["builds"].values():  # the stand-ins are not waited for
        build.proc.kill()
        build.proc.wait()


def test_a_failed_background_build_leaves_the_env_eager_with_one_notice(monkeypatch, background, caplog):
    calls: list = []
    _install_fake_builds(monkeypatch, calls)
    monkeypatch.setenv("FAKE_BUILD_FAIL", "1")
    monkeypatch.setenv("FAKE_BUILD_SECONDS", "0")
    ref = _episode(compile=False, mode="P0")
    with caplog.at_level(logging.WARNING, logger="swarm_env"):
        got = _episode(mode="P0")
        assert compilation.wait_for_packages(timeout=60)
        got2 = _episode(mode="P0")  # the same configuration: eager, nothing started again
    _assert_same(ref, got)  # all eager: bit for bit
    _assert_same(ref, got2)
    fails = [r.getMessage() for r in caplog.records if "background build of" in r.getMessage()]
    assert len(fails) == 1 and "the compiler exploded (simulated)" in fails[0], fails
    assert len(compilation._decisions["eager"]) == 1 and not compilation._decisions["builds"] and not calls
    assert list(background.iterdir()) == []


def test_the_job_describes_the_decision_exactly(empty_cache):
    from swarm_env.envs.episode import EngagementCore, make_config
    from swarm_env.sim import physics

    core = EngagementCore(make_config(mode="P3", action_repeat=N_SUB, shaping_attackers=0.1, **HOT), seed=0)
    readout = core.readout("global")
    spec = core.sim._decision_spec(N_SUB, readout)
    make = functools.partial(physics.decision_function, core.sim.params, core.sim.mode, N_SUB, readout)
    job = json.loads(json.dumps(compilation._describe_job(spec, make)))
    back = compilation._decode_spec(job["spec"])
    assert back == spec and repr(back) == repr(spec) and compilation._package_path(back) == compilation._package_path(spec)
    assert compilation._resolve(job["make"]) is physics.decision_function
    assert compilation._describe_job(spec, lambda: make()) is None  # not describable: built in this process
    with pytest.raises(ValueError, match="only names of swarm_env"):
        compilation._resolve("os:system")


def test_an_in_process_build_leaves_nothing_in_the_temp_directory(monkeypatch, tmp_path, empty_cache):
    """AOTInductor leaves an ``aotinductor_*`` folder in the temp directory per build: the build runs in a
    private temp directory, deleted afterwards, and the kernels are built for one thread."""
    import torch._inductor
    import torch._inductor.config as inductor_config

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr("tempfile.tempdir", str(tmp))
    seen = {}

    def fake_aoti(ep, package_path):
        import tempfile

        seen["threads"] = inductor_config.cpp.threads
        seen["pch"] = inductor_config.cpp_cache_precompile_headers
        seen["tmpdir"] = os.environ["TMPDIR"]
        left = Path(tempfile.mkdtemp(prefix="aotinductor_"))
        (left / "model.so").write_bytes(b"x" * 1000)
        Path(package_path).write_bytes(b"package")
        return package_path

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", fake_aoti)
    path = empty_cache / "aot" / "decision-x.pt2"
    compilation.build_aot_package(lambda x: (x + 1,), [torch.zeros(2)], path)
    assert path.read_bytes() == b"package" and seen["threads"] == 1 and seen["pch"] is False
    assert Path(seen["tmpdir"]).parent == tmp and list(tmp.iterdir()) == []


@pytest.mark.slow
def test_a_real_background_build_from_an_empty_cache(tmp_path):
    """A fresh process, an empty cache: the first step runs eagerly without importing inductor, a
    builder process builds the package, the env switches to it; no temp folder is left."""
    code = r"""
import json, sys, time
import numpy as np, torch
torch.set_num_threads(1)
from swarm_env.envs.hvu_defense_v0 import parallel_env
from swarm_env.sim import compilation
env = parallel_env(mode="P2", action_repeat=3, **json.loads(sys.argv[1]))
env.reset(seed=0)
act = {a: np.zeros(3, np.float32) for a in env.agents}
t0 = time.perf_counter(); env.step(act); first = time.perf_counter() - t0
inductor = "torch._inductor" in sys.modules
assert compilation.wait_for_packages(timeout=900)
env.step(act)
print(json.dumps({"first": first, "inductor": inductor, "switched": compilation._decisions["switched"],
                  "eager": len(compilation._decisions["eager"])}))
"""
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("SWARM_NO_COMPILE", "SWARM_COMPILE_WAIT")}
    env.update(TMPDIR=str(tmp), TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "inductor"))
    run = subprocess.run([sys.executable, "-c", code, json.dumps({**HOT, "t_final": 30.0})], env=env,
                         capture_output=True, text=True, timeout=1200, check=False)
    assert run.returncode == 0, run.stderr[-3000:]
    out = json.loads(run.stdout.splitlines()[-1])
    assert not out["inductor"] and out["switched"] == 1 and out["eager"] == 0, out
    assert "stepping eagerly" in run.stderr
    assert list(tmp.iterdir()) == []
    assert len(list((tmp_path / "inductor" / "aot").glob("decision-*.pt2"))) == 1


def test_the_builder_waits_for_another_builder_of_the_same_package_and_then_finds_it(tmp_path):
    """The real builder's lock: while another process builds the package (holds its lock), a second
    builder waits; when the package is there it exits at once (nothing imported, nothing built), and
    removes its job folder and the lock file."""
    import fcntl

    job, package = tmp_path / "job", tmp_path / "decision-x.pt2"
    job.mkdir()
    lock_path = str(package) + ".lock"
    with open(lock_path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # "another builder"
        proc = subprocess.Popen([sys.executable, "-c", compilation._BUILDER, str(job), lock_path, str(package)])
        time.sleep(0.5)
        assert proc.poll() is None  # waiting for the lock
        package.write_bytes(b"built by the other")
    assert proc.wait(timeout=60) == 0
    assert not job.exists() and not os.path.exists(lock_path) and package.read_bytes() == b"built by the other"
