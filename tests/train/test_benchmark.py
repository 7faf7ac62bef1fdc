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
    with pytest.raises(ConfigError, match="exactly one of spec, open_loop, train"):
        _suite(controllers=[{"label": "x"}])
    with pytest.raises(ConfigError, match="not a task of the suite"):
        _suite(controllers=[{"label": "g", "spec": "greedy", "tasks": ["nope"]}])
    with pytest.raises(ValueError, match="unknown field"):
        _suite(tasks=[{**TINY, "colour": "red"}])
    with pytest.raises(ConfigError, match="open_loop takes"):
        _suite(controllers=[{"label": "p", "open_loop": {"iterations": 3}}])
    with pytest.raises(ConfigError, match="task_draws names 'nope'"):
        _suite(task_draws={"nope": 3})
    with pytest.raises(ConfigError, match="not a task of the suite"):
        _suite(controllers=[{"label": "s", "train": {"nope": "dagger_task_small"}}])
    with pytest.raises(ConfigError, match="replan goes with open_loop"):
        _suite(controllers=[{"label": "s", "train": "dagger_task_small", "replan": {"iters": 1}}])
    trained = _suite(controllers=[{"label": "s", "train": {"tiny": "dagger_task_small"}}]).controllers[0]
    assert trained.kind == "learned" and trained.runs_on("tiny") and trained.train_config("tiny") == "dagger_task_small"


def test_a_task_can_have_more_held_out_draws_than_the_suite(tmp_path):
    res = run_benchmark(_suite(draws=1, task_draws={"tiny": 2}, runs=2,
                               controllers=[{"label": "stationary", "spec": "stationary"}]), tmp_path, log=lambda *_: None)
    assert res["rows"][0]["draws"] == ["p1000000-l1000000", "p1000001-l1000001"]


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


def test_mpc_from_the_per_draw_plan_is_closed_loop_and_starts_from_that_plan(tmp_path):
    """replan: beside open_loop: the same per-draw plan, then re-planned after P0's losses; its row is
    closed loop and its plan's build time is counted per draw."""
    ol = {"iters": 1, "order": 3}
    cfg = _suite(draws=1, runs=3, controllers=[{"label": "plan", "open_loop": ol},
                                               {"label": "mpc from plan", "open_loop": ol,
                                                "replan": {"replan_every": 0.5, "iters": 1, "min_horizon": 0.5}}])
    rows = {r["label"]: r for r in run_benchmark(cfg, tmp_path, log=lambda *_: None)["rows"]}
    m = rows["mpc from plan"]
    assert m["family"] == "closed_loop" and m["per_draw_build_s"] > 0 and m["online_s_per_engagement"] > 0
    assert m["best_open_loop"] == "plan" and "paired_difference_to_best_open_loop" in m
    with pytest.raises(ConfigError, match="replan re-plans from the per-draw plan"):
        _suite(controllers=[{"label": "x", "spec": "greedy", "replan": {"iters": 1}}])
    with pytest.raises(ConfigError, match="replan takes"):
        _suite(controllers=[{"label": "x", "open_loop": ol, "replan": {"iterz": 1}}])


def _board():
    def est(m, lo, hi):
        return {"mean": m, "lo": lo, "hi": hi, "se": 0.1, "clusters": 2}

    rows = [
        {"task": "a", "label": "plan", "family": "open_loop", "draws": ["d1", "d2"], "hvu_survival_rb": est(0.4, 0.2, 0.6),
         "paired_difference_to_best_open_loop": est(0.0, 0.0, 0.0), "best_open_loop": "plan", "non_saturated": True},
        {"task": "a", "label": "mpc", "family": "closed_loop", "draws": ["d1", "d2"],
         "hvu_survival_rb": est(0.61, 0.5, 0.72), "paired_difference_to_best_open_loop": est(0.21, 0.1, 0.32),
         "best_open_loop": "plan", "non_saturated": True},
        {"task": "b", "label": "plan", "family": "open_loop", "draws": ["d1"], "hvu_survival_rb": est(0.95, 0.9, 1.0),
         "paired_difference_to_best_open_loop": est(0.0, 0.0, 0.0), "best_open_loop": "plan", "non_saturated": False},
    ]
    return {"suite": {"name": "s", "runs": 10, "seed": 0}, "rows": rows, "not_run": []}


def test_headline_table_names_its_source_and_every_cell():
    from train.benchmark import headline_markdown

    md = headline_markdown(_board(), "docs/x.json", "swarm benchmark --suite s")
    assert "[`docs/x.json`](docs/x.json)" in md and "`swarm benchmark --suite s`" in md
    assert "| controller | family | a (2 draws) | b (1 draws) |" in md
    lines = md.splitlines()
    mpc = next(ln for ln in lines if ln.startswith("| mpc "))
    assert "0.610 [0.500, 0.720]<br>+0.210 [+0.100, +0.320]" in mpc and mpc.endswith("| not run |")
    assert "closed loop" in mpc and lines.index(mpc) < lines.index(next(ln for ln in lines if ln.startswith("| plan ")))
    assert "a yes, b no" in md
    assert headline_markdown(_board(), "docs/x.json", "swarm benchmark --suite s") == md  # pure


def test_publish_headline_replaces_only_the_marked_section(tmp_path):
    from train.benchmark import HEADLINE_END, HEADLINE_START, headline_source, publish_headline

    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n\n{HEADLINE_START} (old) -->\nold table 0.123\n{HEADLINE_END}\n\nafter\n")
    (tmp_path / "docs").mkdir()
    src = tmp_path / "docs" / "board.json"
    src.write_text(json.dumps(_board()))
    publish_headline(readme, src, "swarm benchmark --suite s")
    text = readme.read_text()
    assert text.startswith("# title\n\nbefore\n\n") and text.endswith(f"{HEADLINE_END}\n\nafter\n")
    assert "0.123" not in text and "0.610 [0.500, 0.720]" in text and headline_source(text) == "docs/board.json"
    readme.write_text("no markers here\n")
    with pytest.raises(ValueError, match="no headline section"):
        publish_headline(readme, src, "x")
    assert readme.read_text() == "no markers here\n"  # nothing lost


def test_the_readme_headline_is_the_leaderboard_it_names():
    """No copied numbers: the README's headline section is exactly what its source JSON renders to."""
    from pathlib import Path

    from train.benchmark import HEADLINE_END, HEADLINE_START, headline_markdown, headline_source

    root = Path(__file__).resolve().parents[2]
    text = (root / "README.md").read_text()
    source = headline_source(text)
    assert source is not None, "the README's headline section names no source (swarm benchmark --headline README.md)"
    section = text[text.index(HEADLINE_START):text.index(HEADLINE_END)]
    body = section.split("## Headline comparison\n\n", 1)[1]
    cmd = body.split(" by `", 1)[1].split("`; do not edit", 1)[0]
    assert body == headline_markdown(json.loads((root / source).read_text()), source, cmd)
