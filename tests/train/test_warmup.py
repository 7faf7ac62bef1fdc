"""``swarm warmup``: packages built in the foreground for the faces' configurations, found by later envs."""

from __future__ import annotations

import numpy as np
import pytest

from swarm_env.sim import compilation
from train.cli import main


@pytest.fixture
def fake_builds(monkeypatch, tmp_path, compile_enabled):
    """Builds that write a marker (no compiler) and load as the pure decision function, in an empty cache."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    monkeypatch.delenv("SWARM_COMPILE_WAIT", raising=False)  # warmup sets it itself (restored by monkeypatch)
    monkeypatch.setenv("SWARM_COMPILE_WAIT", "")
    compilation.reset_compiled_decisions()
    built, fns = [], {}

    def build(fn, args, path):
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        path.write_bytes(b"fake package")
        path.chmod(0o600)
        fns[path] = fn
        built.append(path)

    def load(path, args):
        if not path.exists():
            return None

        class Loader:
            def run(self, a):
                return list(fns[path](*a))

        return compilation.AotRunner(Loader(), compilation.AotRunner.signature_of(args))

    monkeypatch.setattr(compilation, "build_aot_package", build)
    monkeypatch.setattr(compilation, "load_aot_package", load)
    yield built
    compilation.reset_compiled_decisions()


def test_warmup_builds_one_package_per_face_and_mode_and_says_so(fake_builds, capsys):
    assert main(["warmup", "--mode", "P0", "--mode", "P2", "--set", "t_final=2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    # the native libraries first (built by the suite's start: cached), then one line per package
    assert [ln.split(":")[0] for ln in lines[:2]] == ["native pair kernel", "native step"]
    assert all("cached already" in ln for ln in lines[:2]), lines
    out = lines[2:]
    assert len(fake_builds) == 4 and len(set(fake_builds)) == 4  # (P0, P2) x (ParallelEnv/AEC, Gymnasium)
    assert len(out) == 4 and all("built in" in line for line in out), out
    assert "ParallelEnv and its AEC view" in out[0] and "Gymnasium" in out[1]
    # a second run (a later process: nothing kept in memory) finds them all
    compilation.reset_compiled_decisions()
    assert main(["warmup", "--mode", "P0", "--mode", "P2", "--set", "t_final=2"]) == 0
    out = capsys.readouterr().out.splitlines()[2:]
    assert len(fake_builds) == 4 and all("cached already" in line for line in out), out


def test_an_env_after_warmup_runs_compiled_from_its_first_decision(fake_builds, monkeypatch):
    from swarm_env.envs.hvu_defense_v0 import parallel_env

    assert main(["warmup", "--mode", "P1", "--face", "parallel", "--set", "t_final=2"]) == 0
    compilation.reset_compiled_decisions()
    monkeypatch.delenv("SWARM_COMPILE_WAIT", raising=False)  # the default: background builds

    def never(*a, **k):
        raise AssertionError("a warmed-up configuration starts no build")

    monkeypatch.setattr(compilation, "_start_background_build", never)
    env = parallel_env(mode="P1", t_final=2)
    env.reset(seed=0)
    env.step({a: np.zeros(3, np.float32) for a in env.agents})
    assert compilation._decisions["loaded"] == 1


def test_warmup_refuses_a_compile_option(capsys):
    assert main(["warmup", "--env", "compile=false"]) != 0
    assert "--env compile=" in capsys.readouterr().err


def test_warmup_names_a_bad_option(capsys):
    assert main(["warmup", "--env", "frameskip=2"]) != 0
    err = capsys.readouterr().err
    assert "--env" in err and "frameskip" in err
    assert main(["warmup", "--set", "t_finall=2"]) != 0
    assert "t_finall" in capsys.readouterr().err
