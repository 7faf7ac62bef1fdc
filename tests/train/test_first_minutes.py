"""What a newcomer meets first (issue 25): a command line that answers at once (``--help``, ``X --help``
and argument errors never import torch), config names that a folder of the same name never shadows,
every default output under ``runs/``, and nothing the CLI or the README runs writes a tracked file."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

_HELP_CHILD = """
import json, sys
from train.cli import build_parser, main
_, mods = build_parser()
out = {}
for argv in [["--help"], *[[name, "--help"] for name in sorted(mods)], ["simulate", "--runs", "x"],
             ["optimize", "--order", "0", "--out", "o"], ["train", "--threads", "0"]]:
    try:
        main(argv)
    except SystemExit as exc:
        out[" ".join(argv)] = [exc.code, "torch" in sys.modules]
print("RESULT " + json.dumps(out))
"""


def _env(extra_path: Path = ROOT) -> dict[str, str]:
    return {"PYTHONPATH": str(extra_path), "PATH": "/usr/bin:/bin", "HOME": str(Path.home())}


def test_help_and_argument_errors_never_import_torch(tmp_path):
    p = subprocess.run([sys.executable, "-c", _HELP_CHILD], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                       env=_env())
    line = next(ln for ln in p.stdout.splitlines() if ln.startswith("RESULT "))
    res = json.loads(line.removeprefix("RESULT "))
    assert len(res) >= 13, res  # swarm --help, every command's --help, three argument errors
    for argv, (code, torch_imported) in res.items():
        assert code == (0 if argv.endswith("--help") else 2), (argv, code)
        assert not torch_imported, f"`swarm {argv}` imported torch"


def test_swarm_help_answers_quickly(tmp_path):
    """About 0.3-0.5 s on a quiet machine (Python, argparse, the environment ids' registration with Gymnasium
    and PettingZoo); torch alone takes several seconds, so a bound of a few seconds catches an eager import
    even on a loaded test machine."""
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "train.cli", "optimize", "--help"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=120, env=_env())
    wall = time.perf_counter() - t0
    assert p.returncode == 0 and "--order" in p.stdout
    assert wall < 6, wall


def test_the_cli_mirrors_of_library_constants_agree_with_the_library():
    import stable_baselines3

    import agents.optimizer
    import agents.policy
    import swarm_env
    from train.commands import _args
    from train.config import SB3_HYPERPARAMETERS, sb3_hyperparameters

    assert _args.MODES == tuple(swarm_env.MODES)
    assert _args.OBJECTIVES == tuple(agents.optimizer.OBJECTIVES)
    assert _args.SB3_ZIP_NOTE == agents.policy.SB3_ZIP_NOTE
    for name, cls in (("ppo", stable_baselines3.PPO), ("sac", stable_baselines3.SAC), ("td3", stable_baselines3.TD3)):
        assert SB3_HYPERPARAMETERS[name] == sb3_hyperparameters(cls), name


def _defaults() -> dict[str, object]:
    """Each command's default output (parsed with only the required arguments)."""
    from train.cli import build_parser
    from train.commands import render, reproduce  # noqa: F401

    parser, _ = build_parser()
    required = {"evaluate": ["--controller", "stationary"], "compare": ["--config", "compare_small"],
                "sweep": ["--config", "sweep_tiny"], "optimize": ["--out", "runs/x"], "bench": []}
    out: dict[str, object] = {}
    for name in ("simulate", "demo", "reproduce", "render", "evaluate", "compare", "sweep", "train"):
        args = parser.parse_args([name, *required.get(name, [])])
        out[name] = args.out
    return out


def test_every_default_output_is_under_runs():
    from train.commands.render import DEFAULT_OUT

    d = _defaults()
    assert d["simulate"] == "runs/simulate" and d["demo"] == "runs/demo" and d["reproduce"] == "runs/reproduce"
    assert d["render"] is None and DEFAULT_OUT.startswith("runs/")  # None: runs/render/episode.<format>
    # None: evaluate prints only; compare, sweep and train name their folder under runs/ from the config
    assert d["evaluate"] is None and d["compare"] is None and d["sweep"] is None and d["train"] is None
    src = {m: (ROOT / "train" / "commands" / f"{m}.py").read_text() for m in ("compare", "sweep", "train")}
    assert 'Path("runs") / "compare"' in src["compare"] and 'Path("runs") / "sweep"' in src["sweep"]
    assert 'Path("runs") / run_name' in src["train"]


def test_a_folder_named_like_a_config_never_shadows_it(tmp_path, monkeypatch):
    from swarm_env import load_scenario
    from train.compare import load_compare_config
    from train.config import load_train_config
    from train.sweep import load_sweep_config

    for name in ("dagger_mpc_early_small", "ppo_shared_small", "small_20v5", "sweep_tiny", "compare_small"):
        (tmp_path / name).mkdir()  # e.g. --out dagger_mpc_early_small, the docs' own pattern
    monkeypatch.chdir(tmp_path)
    assert load_train_config("ppo_shared_small").name == "ppo_shared_small"
    assert load_train_config("dagger_mpc_early_small").algo == "dagger"
    assert load_scenario("small_20v5").name == "small_20v5"
    assert load_sweep_config("sweep_tiny").name == "sweep_tiny"
    assert load_compare_config("compare_small").name == "compare_small"
    (tmp_path / "mine.yaml").write_text((ROOT / "configs" / "train" / "ppo_shared_small.yaml").read_text()
                                        .replace("name: ppo_shared_small", "name: mine"))
    assert load_train_config("mine.yaml").name == "mine"  # a path to a file is read


def test_a_missing_plan_names_the_command_that_builds_it(tmp_path, monkeypatch, capsys):
    from train.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["train", "--config", "dagger_mpc_early_small"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert ("dagger.teacher reads the plan runs/opt_small_early, which does not exist" in err[0]
            or "policy.residual reads the plan runs/opt_small_early, which does not exist" in err[0])
    assert "swarm optimize --scenario small_20v5 --mode P2 --order 12 --iters 20 --out runs/opt_small_early" in err[0]
    assert not (tmp_path / "runs").exists()


def test_docs_commands_write_no_tracked_file():
    """The commands of the README and the docs name outputs under runs/ (never docs/, except the explicit
    ``swarm reproduce --out docs`` that rewrites the shipped report)."""
    import re

    texts = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
    bad = []
    for f in texts:
        for m in re.finditer(r"^\s*(?:\.venv/bin/)?swarm [^\n]*", f.read_text(), re.M):
            cmd = m.group(0)
            for out in re.findall(r"--out\s+(\S+)", cmd):
                if not out.startswith(("runs/", "DIR", "OUT", "RUN", "/tmp")) and not cmd.strip().startswith(
                        "swarm reproduce --out docs"):
                    bad.append(f"{f.name}: {cmd.strip()}")
    assert not bad, bad


# the README's and the docs' commands with their default outputs, on the smallest budgets
_CLONE_COMMANDS = [
    ["simulate", "--scenario", "small_20v5", "--mode", "all", "--runs", "4", "--set", "t_final=2", "--no-progress"],
    ["render", "--t-final", "2", "--no-progress"],
    ["render", "--controller", "greedy", "--scenario", "small_20v5", "--mode", "P0", "--format", "html",
     "--t-final", "2", "--out", "runs/replay_small.html", "--no-progress"],
    ["evaluate", "--controller", "stationary", "--scenario", "small_20v5", "--runs", "4", "--set", "t_final=2",
     "--no-progress"],
    ["reproduce", "--quick", "--no-progress"],
]


@pytest.mark.slow
def test_readme_commands_in_a_clone_leave_git_status_clean(tmp_path):
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        pytest.skip("not a git checkout")
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True, timeout=300)
    for argv in _CLONE_COMMANDS:
        p = subprocess.run([sys.executable, "-m", "train.cli", *argv], cwd=clone, capture_output=True, text=True,
                           timeout=900, env=_env(clone))
        assert p.returncode == 0, (argv, p.stderr[-2000:])
    status = subprocess.run(["git", "-C", str(clone), "status", "--porcelain", "--untracked-files=all"],
                            capture_output=True, text=True, check=True).stdout
    assert status == "", status
    assert (clone / "runs" / "reproduce" / "findings.md").exists() and (clone / "runs" / "render" / "episode.gif").exists()
