"""swarm benchmark: suites, resumable per-cell results, the leaderboard, calibration on training draws."""

from __future__ import annotations

import json

import pytest

from train.benchmark import load_suite, run_benchmark
from train.cli import main
from train.config import ConfigError

TINY = dict(name="tiny", scenario="small_20v5", attackers=[5, 7], defenders=2, azimuth=[-45, 45], distance=[1.5, 2.0],
            spread=2.0, defender_radius=3.0, params={"lambda_a": [0.08, 0.12]}, overrides={"t_final": 2.0, "dt": 0.1})


def _suite(**kw):
    data = dict(name="t", runs=6, draws=2, seed=0, tasks=[TINY],
                controllers=[{"label": "stationary", "spec": "stationary"}, {"label": "greedy", "spec": "greedy"}])
    data.update(kw)
    return load_suite(data)


@pytest.mark.slow
def test_leaderboard_files_rows_and_resume(tmp_path):
    cfg = _suite()
    res = run_benchmark(cfg, tmp_path, log=lambda *_: None)
    rows = {r["label"]: r for r in res["rows"]}
    assert set(rows) == {"stationary", "greedy"}
    st = rows["stationary"]
    assert st["family"] == "open_loop" and rows["greedy"]["family"] == "closed_loop"
    assert st["runs"] == 12 and st["hvu_survival_rb"]["clusters"] == 2
    assert st["best_open_loop"] == "stationary" and st["paired_difference_to_best_open_loop"]["mean"] == 0
    assert 0 <= st["hvu_survival_rb"]["lo"] <= st["hvu_survival_rb"]["mean"] <= st["hvu_survival_rb"]["hi"] <= 1
    for name in ("leaderboard.md", "leaderboard.json", "leaderboard.png"):
        assert (tmp_path / name).stat().st_size > 0
    cells = sorted((tmp_path / "results").rglob("*.json"))
    assert len(cells) == 4
    saved = json.loads(cells[0].read_text())
    assert saved["ident"]["draw"]["heldout"] is True and len(saved["per_run"]["hvu_rb"]) == 6
    stamps = [c.stat().st_mtime_ns for c in cells]
    again = run_benchmark(cfg, tmp_path, log=lambda *_: None)  # resumes: nothing re-evaluated
    assert [c.stat().st_mtime_ns for c in cells] == stamps
    assert again["rows"][0]["hvu_survival_rb"] == res["rows"][0]["hvu_survival_rb"]
    with pytest.raises(ConfigError, match="another draw or controller"):
        run_benchmark(_suite(runs=7), tmp_path, log=lambda *_: None)
    more = _suite(controllers=[{"label": "stationary", "spec": "stationary"}, {"label": "greedy", "spec": "greedy"},
                               {"label": "screen", "spec": "screen"}])
    saved_only = run_benchmark(more, tmp_path, only_saved=True, log=lambda *_: None)
    assert [r["label"] for r in saved_only["rows"]] == ["stationary", "greedy"]
    assert "tiny / screen: draws" in saved_only["markdown"] and not (tmp_path / "results" / "tiny" / "screen").exists()
    md = (tmp_path / "leaderboard.md").read_text()
    assert "HVU survival, RB" in md and "paired diff. to best open loop" in md


def test_bad_suites_are_refused_before_anything_runs():
    with pytest.raises(ConfigError, match="exactly one of spec, open_loop"):
        _suite(controllers=[{"label": "x"}])
    with pytest.raises(ConfigError, match="not a task of the suite"):
        _suite(controllers=[{"label": "g", "spec": "greedy", "tasks": ["nope"]}])
    with pytest.raises(ValueError, match="unknown field"):
        _suite(tasks=[{**TINY, "colour": "red"}])
    with pytest.raises(ConfigError, match="open_loop takes"):
        _suite(controllers=[{"label": "p", "open_loop": {"iterations": 3}}])


def test_cli_names_the_draws(tmp_path, capsys):
    path = tmp_path / "suite.yaml"
    import yaml

    path.write_text(yaml.safe_dump(dict(name="t", runs=4, draws=1, tasks=[TINY],
                                        controllers=[{"label": "stationary", "spec": "stationary"}])))
    rc = main(["benchmark", "--suite", str(path), "--param-seeds", "1000003", "--layout-seeds", "1000000-1000001",
               "--out", str(tmp_path / "o"), "--threads", "1"])
    assert rc == 0
    names = sorted(p.name for p in (tmp_path / "o" / "results").rglob("*.json"))
    assert names == ["p1000003-l1000000.json", "p1000003-l1000001.json"]
    assert main(["benchmark", "--suite", str(path), "--layout-seeds", "x", "--out", str(tmp_path / "o")]) == 2
    assert "--layout-seeds" in capsys.readouterr().err


@pytest.mark.slow
def test_calibration_runs_on_training_draws_only(tmp_path):
    from train.benchmark import calibrate

    res = calibrate(_suite(runs=4), "tiny", "lambda_a", [0.05, 0.2], "stationary", 2, tmp_path, log=lambda *_: None)
    assert [r["value"] for r in res["table"]] == [0.05, 0.2]
    assert res["table"][0]["hvu_survival_rb"] > res["table"][1]["hvu_survival_rb"]  # stronger fire, lower survival
    cells = list(tmp_path.rglob("p*.json"))
    assert cells and all(not json.loads(c.read_text())["ident"]["draw"]["heldout"] for c in cells)


@pytest.mark.slow
def test_per_draw_open_loop_plan_row(tmp_path):
    cfg = _suite(draws=1, controllers=[{"label": "stationary", "spec": "stationary"},
                                       {"label": "plan", "open_loop": {"iters": 1, "order": 3}}])
    rows = {r["label"]: r for r in run_benchmark(cfg, tmp_path, log=lambda *_: None)["rows"]}
    assert rows["plan"]["per_draw_build_s"] > 0 and rows["plan"]["family"] == "open_loop"
    assert rows["plan"]["best_open_loop"] in ("plan", "stationary")
