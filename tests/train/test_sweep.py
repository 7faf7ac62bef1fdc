"""``swarm sweep``: config errors, seeds, local vs Ray tables, failing jobs, dying workers, kill and resume."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from train.cli import main
from train.config import ConfigError
from train.sweep import (
    NONDETERMINISTIC_COLUMNS,
    ResultTable,
    expand_jobs,
    load_sweep_config,
    read_results,
    run_sweep,
)

ROOT = Path(__file__).resolve().parents[2]
TINY_SCENARIO = {"t_final": 6.0, "attacker_distance": 5.0}


def _tiny(**extra):
    """2 x 2 ratios x 2 variants, plus one point whose optimisation raises (order 1 < 2)."""
    cfg = {
        "name": "tiny",
        "seed": 3,
        "base": {"kind": "simulate", "scenario": "small_20v5", "scenario_overrides": TINY_SCENARIO,
                 "eval": {"mode": "P0", "runs": 8}},
        "variants": [
            {"label": "stationary", "controller": "stationary"},
            {"label": "optimised", "kind": "optimize_evaluate",
             "optimize": {"mode": "P2", "order": 4, "iters": 1, "stationary_iters": 0, "starts": ["heuristic"]}},
        ],
        "grid": {"sigma_ratio": [1.5, 6], "lambda_ratio": [2, 8]},
        "points": [{"sigma_ratio": 1.5, "lambda_ratio": 2, "optimize.order": 1}],
        "execution": {"workers": 2},
    }
    cfg.update(extra)
    return cfg


def _comparable(path: Path) -> dict[str, dict]:
    return {r["job_id"]: {k: v for k, v in r.items() if k not in NONDETERMINISTIC_COLUMNS} for r in read_results(path)}


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep") / "local"
    res = run_sweep(load_sweep_config(_tiny()), out, backend="local", log=lambda s: None)
    return out, res


# -- config ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(("change", "needles"), [
    ({"grid": {"sigma_rato": [1, 2]}}, ["grid.sigma_rato", "unknown parameter 'sigma_rato'", "sigma_ratio"]),
    ({"grid": {"mode": ["P1"]}}, ["grid.mode", "eval.mode"]),
    ({"grid": {"lambda_ratio": [2, 500]}}, ["grid point 1", "lambda_ratio=500", "lambda_d", "dt"]),
    ({"points": [{"n_defenders": -1}]}, ["points.0", "n_defenders"]),
    ({"grid": {"optimize.itres": [1]}}, ["grid.optimize.itres", "iters"]),
    ({"variants": [{"label": "o", "kind": "optimize_evaluate", "optimize": {"iterations": 3}}]},
     ["variants.0.optimize", "iterations"]),
    ({"execution": {"workers": 0}}, ["execution.workers"]),
    ({"replicates": "two"}, ["replicates"]),
    ({"summary": {"x": "sigma_d"}}, ["summary.x", "sigma_d"]),
    ({"bogus": 1}, ["unknown key 'bogus'"]),
    ({"grid": {"sigma_ratio": []}}, ["grid.sigma_ratio", "at least one"]),
    ({"base": {"controller": "no_such_controller"}, "variants": []}, ["controller", "no_such_controller"]),
])
def test_config_errors_name_the_field(change, needles):
    with pytest.raises(ConfigError) as err:
        load_sweep_config(_tiny(**change))
    for needle in needles:
        assert needle in str(err.value), (needle, str(err.value))


def test_cli_reports_a_config_error(tmp_path, capsys):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(yaml.safe_dump(_tiny(grid={"sigma_rato": [1]})))
    assert main(["sweep", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "sigma_rato" in capsys.readouterr().err


def test_shipped_configs_load():
    cfg = load_sweep_config("sweep_ratios")
    jobs = expand_jobs(cfg)
    assert len(jobs) == 18 and {j["kind"] for j in jobs} == {"simulate", "optimize_evaluate"}
    assert len(expand_jobs(load_sweep_config("sweep_tiny"))) == 16


# -- jobs and seeds ------------------------------------------------------------------------------
def test_ratios_apply_to_the_point_scenario():
    cfg = load_sweep_config(_tiny(points=[{"sigma_ratio": 2, "sigma_a": 3.0, "lambda_ratio": 4}], variants=[],
                                  grid={}))
    (job,) = expand_jobs(cfg)
    assert job["scenario_overrides"]["sigma_d"] == 6.0 and job["scenario_overrides"]["sigma_a"] == 3.0
    assert job["scenario_overrides"]["lambda_d"] == pytest.approx(0.2)  # 4 x small_20v5's lambda_a = 0.05


def test_job_ids_and_seeds_do_not_depend_on_order():
    a = {j["job_id"]: (j["seed"], j["layout_seed"]) for j in expand_jobs(load_sweep_config(_tiny(replicates=2)))}
    rev = _tiny(replicates=2, grid={"lambda_ratio": [8, 2], "sigma_ratio": [6, 1.5]})
    rev["variants"] = rev["variants"][::-1]
    b = {j["job_id"]: (j["seed"], j["layout_seed"]) for j in expand_jobs(load_sweep_config(rev))}
    assert a == b and len(a) == 2 * 2 * (4 + 1)
    assert len({s for s, _ in a.values()}) == len(a)  # per_job: every job its own seed
    other = {j["job_id"] for j in expand_jobs(load_sweep_config(_tiny(replicates=2, seed=4)))}
    assert not other & set(a)  # another sweep seed: other jobs
    paired = expand_jobs(load_sweep_config(_tiny(replicates=2, seeding="paired")))
    by_rep = {}
    for j in paired:
        by_rep.setdefault(j["replicate"], set()).add((j["seed"], j["layout_seed"]))
    assert [len(v) for v in by_rep.values()] == [1, 1] and by_rep[0] != by_rep[1]  # one draw per replicate


def test_table_cuts_a_half_written_line(tmp_path):
    path = tmp_path / "t.csv"
    t = ResultTable(path, ["job_id", "status", "x"])
    t.append({"job_id": "a", "status": "ok", "x": 1.5})
    t.close()
    with open(path, "a") as fh:
        fh.write("b,ok,2.")  # killed mid-write
    assert [r["job_id"] for r in read_results(path)] == ["a"]
    t = ResultTable(path, ["job_id", "status", "x"])
    t.append({"job_id": "b", "status": "ok", "x": 2.5})
    t.close()
    assert path.read_text() == "job_id,status,x\na,ok,1.5\nb,ok,2.5\n"
    with pytest.raises(ValueError, match="other columns"):
        ResultTable(path, ["job_id", "status", "y"])


# -- running -------------------------------------------------------------------------------------
def test_a_job_that_raises_is_recorded_and_the_rest_finish(local_sweep):
    out, res = local_sweep
    assert (res["total"], res["ran"], res["ok"], res["errors"]) == (10, 10, 9, 1)
    rows = read_results(out / "results.csv")
    assert len(rows) == 10 and len({r["job_id"] for r in rows}) == 10
    (bad,) = [r for r in rows if r["status"] == "error"]
    assert bad["label"] == "optimised" and bad["optimize.order"] == 1
    assert "ValueError" in bad["error"] and "order must be >=" in bad["error"]
    for r in rows:
        if r["status"] == "ok":
            assert 0 <= r["hvu_lo"] <= r["hvu_survival"] <= r["hvu_hi"] <= 1 and r["runs"] == 8
    for f in ("summary.png", "summary.md", "summary.csv", "config.yaml", "versions.json"):
        assert (out / f).stat().st_size > 0, f
    assert "| optimised | 6 | 8 |" in (out / "summary.md").read_text()
    assert len(list((out / "jobs").glob("*/trajectory.npz"))) == 4


def test_rerun_skips_finished_jobs_and_retries_errors(local_sweep, tmp_path):
    out, _ = local_sweep
    import shutil

    copy = tmp_path / "again"
    shutil.copytree(out, copy)
    before = _comparable(copy / "results.csv")
    res = run_sweep(load_sweep_config(_tiny()), copy, backend="local", log=lambda s: None, summary=False)
    assert (res["skipped"], res["ran"], res["errors"]) == (9, 1, 1)  # only the errored job ran again
    assert len(read_results(copy / "results.csv", latest=False)) == 11
    assert _comparable(copy / "results.csv") == before  # same seeds, same error


def test_local_and_ray_backends_give_identical_tables(local_sweep, tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install '.[ray]'; `make test` installs it)")
    out, _ = local_sweep
    res = run_sweep(load_sweep_config(_tiny()), tmp_path / "ray", backend="ray", log=lambda s: None, summary=False)
    assert (res["ran"], res["ok"], res["errors"]) == (10, 9, 1)
    ray_rows = read_results(tmp_path / "ray" / "results.csv")
    assert {r["backend"] for r in ray_rows} == {"ray"}
    assert _comparable(tmp_path / "ray" / "results.csv") == _comparable(out / "results.csv")


def crash_once(job):
    """A python job whose first attempt kills its worker process."""
    marker = Path(job["job_dir"]) / "crashed"
    if not marker.exists():
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text("x")
        os._exit(1)
    return {"hvu_survival": 1.0, "mode": "P0", "runs": 1}


def always_crash(job):
    os._exit(1)


def fine(job):
    return {"hvu_survival": {"mean": 0.5, "lo": 0.4, "hi": 0.6}, "mode": "P0", "runs": 10,
            "extra": {"x": job["params"]["arg.x"]}}


def test_dead_workers_are_retried_then_recorded(tmp_path):
    base = {"kind": "python", "scenario": "small_20v5", "function": "tests.train.test_sweep:fine"}
    cfg = load_sweep_config({
        "name": "crashy", "base": base, "grid": {"arg.x": [1]},
        "variants": [{"label": "fine"}, {"label": "crash once", "function": "tests.train.test_sweep:crash_once"},
                     {"label": "always crash", "function": "tests.train.test_sweep:always_crash"}],
        "execution": {"workers": 1, "max_retries": 1},
    })
    res = run_sweep(cfg, tmp_path / "out", backend="local", log=lambda s: None, summary=False)
    rows = {r["label"]: r for r in read_results(tmp_path / "out" / "results.csv")}
    assert (res["ok"], res["errors"]) == (2, 1)
    assert rows["fine"]["status"] == "ok" and rows["fine"]["extra"] == '{"x": 1}'
    assert rows["crash once"]["status"] == "ok" and rows["crash once"]["attempts"] == 2
    assert rows["always crash"]["status"] == "error" and rows["always crash"]["attempts"] == 2
    assert "died" in rows["always crash"]["error"]


def test_killed_sweep_resumes_with_only_the_missing_jobs(tmp_path, capsys):
    cfg = _tiny(variants=[], points=[], replicates=3, grid={"sigma_ratio": [1.5, 3, 6], "lambda_ratio": [2, 4, 8]},
                execution={"workers": 1})
    cfg["base"]["eval"]["runs"] = 16
    path = tmp_path / "kill.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "out"
    table = out / "results.csv"
    total = 27
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "train", "sweep", "--config", str(path), "--out", str(out)],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(read_results(table)) < 3:
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the driver and its pool workers
        proc.wait()
    done_before = {r["job_id"] for r in read_results(table)}
    kept = table.read_bytes()
    kept = kept[: kept.rfind(b"\n") + 1]
    assert 3 <= len(done_before) < total, "the sweep finished before it could be killed"
    capsys.readouterr()
    assert main(["sweep", "--config", str(path), "--out", str(out)]) == 0
    log = capsys.readouterr().out
    assert f"{total} jobs, {len(done_before)} already finished, running {total - len(done_before)} on local" in log
    rows = read_results(table, latest=False)
    ids = [r["job_id"] for r in rows]
    assert len(ids) == total and len(set(ids)) == total  # nothing lost, nothing duplicated
    assert table.read_bytes().startswith(kept)  # the rows written before the kill are untouched
    resumed = [r for r in rows if r["job_id"] not in done_before]
    assert len(resumed) == total - len(done_before)  # only the missing jobs ran
    assert all(r["status"] == "ok" for r in rows)
