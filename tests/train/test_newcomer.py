"""A newcomer's first hour (issue 15): clean interrupts, one results schema, run folders that
describe themselves, config errors that name the field and the fix, consistent options."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from train.cli import build_parser, main
from train.runs import command_line

ROOT = Path(__file__).resolve().parents[2]
TINY = ["--scenario", "small_20v5", "--set", "t_final=5", "--no-progress"]


# -- Ctrl-C ------------------------------------------------------------------------------------
def _interrupt(argv: list[str], ready, tmp_path: Path, timeout: float = 240.0) -> tuple[int, str, str]:
    """Start ``swarm ARGV`` in a subprocess, send SIGINT once ``ready()`` holds (then 1 s more)."""
    out, err = tmp_path / "stdout", tmp_path / "stderr"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    with open(out, "w") as fo, open(err, "w") as fe:
        # SIGINT's default action in the child: a shell's background job (nohup, `cmd &`) inherits SIGINT
        # ignored, and Python then never raises KeyboardInterrupt, whatever the command does
        proc = subprocess.Popen([sys.executable, "-m", "train.cli", *argv], cwd=ROOT, stdout=fo, stderr=fe, env=env,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            t0 = time.monotonic()
            while not ready() and proc.poll() is None and time.monotonic() - t0 < timeout:
                time.sleep(0.2)
            assert proc.poll() is None, f"finished before the interrupt: {err.read_text()[-2000:]}"
            time.sleep(1.0)
            proc.send_signal(signal.SIGINT)
            rc = proc.wait(timeout=120)
        finally:  # never leave a long job running behind a failed test
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    return rc, out.read_text(), err.read_text()


def test_ctrl_c_in_simulate_is_one_line_exit_130_and_marks_the_folder(tmp_path):
    run = tmp_path / "sim"
    rc, _, err = _interrupt(["simulate", "--scenario", "small_20v5", "--mode", "all", "--runs", "64", "--set",
                             "t_final=600", "--out", str(run)], lambda: (run / "INCOMPLETE").exists(), tmp_path)
    assert rc == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    assert err.strip().splitlines()[-1] == "swarm simulate: interrupted"
    assert (run / "INCOMPLETE").exists() and not (run / "results.json").exists()
    assert "did not finish" in (run / "INCOMPLETE").read_text()


def test_ctrl_c_in_train_names_the_run_folder_and_how_to_resume(tmp_path):
    run = tmp_path / "run"
    rc, out, err = _interrupt(["train", "--config", "ppo_shared_small", "--set", "total_timesteps=1e7",
                               "--set", "eval.freq=0", "--out", str(run), "--no-progress"],
                              lambda: (run / "tb").exists(), tmp_path)
    assert rc == 130, err
    assert out.splitlines()[0] == f"run folder: {run}"
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == f"swarm train: interrupted; resume with: swarm train --resume {run}"


# -- one results schema --------------------------------------------------------------------------
def _check_interval(d: dict) -> None:
    assert set(d) == {"mean", "lo", "hi"} and d["lo"] <= d["mean"] <= d["hi"]


def test_simulate_results_follow_evaluate_schema_with_curves_beside(tmp_path):
    out = tmp_path / "sim"
    assert main(["simulate", "--mode", "all", "--runs", "16", "--out", str(out), *TINY]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["curves"] == "curves.csv"
    ev_out = tmp_path / "ev"
    assert main(["evaluate", "--controller", "stationary", "--mode", "P0", "--runs", "16", "--out", str(ev_out),
                 *TINY]) == 0
    ev = json.loads((ev_out / "evaluation.json").read_text())
    p0 = res["results"]["P0"]
    for key in ("hvu_survival", "attackers_destroyed", "defenders_lost"):
        _check_interval(p0[key])
        _check_interval(ev[key])
    assert {k for k in ev if k != "controller"} <= set(p0) | {"curves"}
    assert "wall_s" in p0 and not any(k.endswith("_ci95") or k == "wall_time_s" for k in p0)
    # the HVU always survives 5 s: the Wilson bound is exactly 1, the count intervals exactly 0
    assert p0["hvu_survival"]["hi"] == 1.0 and p0["attackers_destroyed"]["lo"] == 0.0
    with open(out / "curves.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {r["label"] for r in rows} == {"P0", "P1", "P2", "P3"}
    assert {"t", "hvu", "hvu_lo", "hvu_hi", "attackers", "defenders_hi"} <= set(rows[0])
    assert (out / "results.json").stat().st_size < 20_000
    assert not (out / "INCOMPLETE").exists()


def test_wilson_bounds_at_zero_and_one_are_exact():
    from swarm_env.sim.stats import wilson_interval

    assert wilson_interval(0, 200)[0] == 0.0 and wilson_interval(200, 200)[1] == 1.0
    assert wilson_interval(1, 200)[0] > 0.0


def test_run_folders_record_the_mode_that_ran_their_own_command_and_usual_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        out = tmp_path / "ev"
        with command_line(["swarm", "demo", "--out", "x"]):  # as `swarm demo` runs its stages
            argv = ["evaluate", "--controller", "stationary", "--mode", "P0", "--runs", "4", "--out", str(out), *TINY]
            assert main(argv) == 0
    finally:
        os.umask(old)
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["scenario"]["mode"] == "P0" and cfg["scenario"]["t_final"] == 5
    assert (out / "command.txt").read_text().split() == ["swarm", *argv]
    for f in out.iterdir():
        assert f.stat().st_mode & 0o777 == 0o644, f


# -- config errors -------------------------------------------------------------------------------
@pytest.mark.parametrize(("argv", "needles"), [
    (["train", "--config", "ppo_shared_small", "--set", "nenvs=3"],
     ["unknown key 'nenvs'; did you mean 'n_envs'?", "(from --set nenvs=3)"]),
    (["train", "--config", "ppo_shared_small", "--set", "eval.freqq=3"], ["did you mean 'freq'?", "known keys of eval"]),
    (["simulate", "--set", "lamda_d=0.1", "--runs", "2"],
     ["invalid --set lamda_d=0.1 (on scenario 'small_20v5')", "did you mean 'lambda_d'?"]),
    (["evaluate", "--controller", "stationary", "--scenario", "small_20v5", "--set", "lamda_d=0.1"], ["--set lamda_d"]),
    (["sweep", "--config", "sweep_ratios", "--set", "replicatess=2"], ["did you mean 'replicates'?"]),
    (["train", "--resume", "{tmp}/sim"], ["not a training run folder"]),
    (["train", "--config", "ppo_shared_small", "--resume", "{tmp}/sim"], ["--config with --resume"]),
    (["bench"], ["name a benchmark", "scale", "make bench-venvs"]),
])
def test_config_errors_name_the_field_and_the_fix(tmp_path, capsys, argv, needles):
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "config.yaml").write_text(yaml.safe_dump({"simulate": {"runs": 2}, "scenario": {}}))
    argv = [a.format(tmp=tmp_path) for a in argv]
    if "--out" not in argv and argv[0] in ("simulate", "sweep"):
        argv += ["--out", str(tmp_path / "out")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"swarm {argv[0]}: error:") and "Traceback" not in err
    for n in needles:
        assert n in err, err
    assert "Extra inputs are not permitted" not in err
    assert not (tmp_path / "out" / "results.csv").exists()


def test_sweep_address_without_a_cluster_is_one_line_and_writes_no_table(tmp_path, capsys, monkeypatch):
    ray = pytest.importorskip("ray")

    def no_cluster(*a, **k):
        raise ConnectionError("Could not find any running Ray instance.\nmore lines")

    monkeypatch.setattr(ray, "init", no_cluster)
    out = tmp_path / "sw"
    assert main(["sweep", "--config", "sweep_ratios", "--backend", "ray", "--address", "auto", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--address auto: no Ray cluster answers there" in err and "ray start --head" in err and "\n" not in err
    assert not (out / "results.csv").exists()


# -- consistent options --------------------------------------------------------------------------
def test_every_help_shows_defaults_and_long_commands_take_threads_and_no_progress():
    parser, _ = build_parser()
    sub = next(a for a in parser._actions if a.choices and "simulate" in a.choices).choices
    for name, p in sub.items():
        for a in p._actions:
            assert a.help or not a.option_strings, (name, a.option_strings)
            if a.option_strings and a.default is not None and a.default is not False and a.default != "==SUPPRESS==":
                assert "default" in p._get_formatter()._get_help_string(a), (name, a.option_strings)
    for name in ("simulate", "evaluate", "optimize", "render", "demo", "train"):
        opts = {o for a in sub[name]._actions for o in a.option_strings}
        assert {"--threads", "--no-progress"} <= opts, name
    set_helps = {a.help for p in sub.values() for a in p._actions if "--set" in a.option_strings}
    assert all(h.startswith("override a ") and "read as YAML" in h for h in set_helps)
    assert "mpc[:PATH]" in sub["evaluate"].format_help() and "greedy" in sub["evaluate"].format_help()


def test_random_is_a_controller_of_every_command(tmp_path):
    assert main(["simulate", "--controller", "random", "--mode", "P2", "--out", str(tmp_path / "s"), *TINY]) == 0
    assert main(["evaluate", "--controller", "random", "--mode", "P2", *TINY]) == 0


def test_render_view_follows_the_fight_and_shows_a_scale():
    import numpy as np
    import torch

    from swarm_env import Simulator, load_scenario
    from swarm_env.viz.render import Renderer
    from train.commands.render import _frame_state

    sc = load_scenario("small_20v5", t_final=20)
    sim = Simulator(sc, 1, seed=[0])
    states = [sim.reset()]
    with torch.no_grad():
        for k in range(sc.n_steps):
            st = sim.step(torch.zeros_like(sim.state.defender_pos))
            if k % 40 == 39:
                states.append(_frame_state(st))
    r = Renderer(sc)
    views = r.follow(states)
    assert len(views) == len(states) and views[-1][1] < 0.8 * r.half  # the swarm has closed in
    frame = r(states[-1], view=views[-1])
    foot = frame[r.panel + 34 - 14:r.panel + 34 - 6, 8:60]
    assert (foot.min(-1) < 100).any()  # the scale bar
    assert not np.array_equal(frame, r(states[-1]))


def test_bench_scale_plots_a_single_n(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    try:
        import bench_scale
    finally:
        sys.path.pop(0)
    rows = [{"path": "neighbor", "batch": 1, "n_attackers": 10000, "seconds_per_step": 0.05}]
    bench_scale._plot(rows, {}, [10000], [1], {}, tmp_path / "scale.png")
    assert (tmp_path / "scale.png").exists()


def test_comparison_colours_follow_the_label_not_the_row():
    from swarm_env.viz.plots import label_colour

    assert label_colour("greedy pursuit") == label_colour("greedy")
    assert len({label_colour(x) for x in ("stationary", "greedy pursuit", "screen", "Bernstein (P2)", "PPO shared")}) == 5
    assert label_colour("my own thing") == label_colour("my own thing")
