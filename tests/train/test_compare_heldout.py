"""Held-out layout sets in comparisons, @label references and up-front spec validation."""

from __future__ import annotations

import pytest

from swarm_env.sim.rng import HELDOUT_LAYOUT_BASE, training_layout_seeds
from train.compare import CompareConfig, run_comparison
from train.config import ConfigError
from train.evaluation import evaluate_controller

TINY = dict(t_final=6.0, attacker_distance=14.0)


def _cfg(**kw) -> CompareConfig:
    base = dict(name="t", scenario="small_20v5", scenario_overrides=TINY, runs=3, seed=0, layout_seed=0,
                heldout_layouts=2,
                optimize_defaults=dict(order=5, iters=1),
                controllers=[
                    dict(label="stationary", spec="stationary"),
                    dict(label="greedy", spec="greedy"),
                    dict(label="per-layout", optimize=dict(mode="P2")),
                    dict(label="robust", optimize=dict(mode="P2", layouts=2, stationary_iters=0)),
                    dict(label="mpc", spec="mpc:@robust?iters=1&replan_every=3"),
                ])
    base.update(kw)
    return CompareConfig(**base)


def test_heldout_comparison_is_paired_and_reports_compute(tmp_path) -> None:
    res = run_comparison(_cfg(), tmp_path, log=lambda s: None)
    rows = {r["label"]: r for r in res["rows"]}
    assert set(rows) == {"stationary", "greedy", "per-layout", "robust", "mpc"}
    for r in rows.values():
        assert r["runs"] == 6 and r["layouts"] == [HELDOUT_LAYOUT_BASE, HELDOUT_LAYOUT_BASE + 1]
        assert len(r["hvu_survival_by_layout"]) == 2
    assert rows["per-layout"]["per_layout_build_s"] > 0 and rows["per-layout"]["build_s"] == 0
    assert rows["robust"]["build_s"] > 0 and rows["robust"]["per_layout_build_s"] == 0
    assert rows["mpc"]["online_s_per_engagement"] > 0
    assert "held-out" in res["markdown"] and "online per engagement" in res["markdown"]
    # the held-out seeds are disjoint from every seed used for fitting
    assert not set(rows["stationary"]["layouts"]) & set(training_layout_seeds(2))


def test_same_controller_twice_gives_identical_rows_paired_draws() -> None:
    from swarm_env.sim.rng import heldout_layout_seeds

    a = evaluate_controller(None, "small_20v5", runs=3, seed=4, layout_seed=0, attacker_layouts=heldout_layout_seeds(2))
    b = evaluate_controller(None, "small_20v5", runs=3, seed=4, layout_seed=0, attacker_layouts=heldout_layout_seeds(2))
    assert a["hvu_survival_by_layout"] == b["hvu_survival_by_layout"] and a["runs"] == 6


def test_a_bad_spec_fails_before_anything_is_built(tmp_path) -> None:
    cfg = _cfg(controllers=[dict(label="per-layout", optimize=dict(mode="P2")),
                            dict(label="typo", spec="greedyy")])
    with pytest.raises(ConfigError, match="typo"):
        run_comparison(cfg, tmp_path, log=lambda s: None)
    assert not (tmp_path / "artifacts").exists()


def test_a_reference_to_a_later_or_missing_label_is_a_config_error() -> None:
    with pytest.raises(ValueError, match="@nope"):
        _cfg(controllers=[dict(label="mpc", spec="mpc:@nope")])


def test_evaluate_cli_heldout_layouts_and_dtype(tmp_path) -> None:
    import json

    from train.cli import main

    out = tmp_path / "ev"
    assert main(["evaluate", "--controller", "greedy", "--scenario", "small_20v5", "--heldout-layouts", "2", "--runs", "3",
                 "--dtype", "float64", "--set", "t_final=4", "--out", str(out), "--no-progress"]) == 0
    e = json.loads((out / "evaluation.json").read_text())
    assert e["runs"] == 6 and e["layouts"] == [HELDOUT_LAYOUT_BASE, HELDOUT_LAYOUT_BASE + 1]
    with pytest.raises(SystemExit) as exc:  # refused when the arguments are parsed
        main(["evaluate", "--controller", "greedy", "--scenario", "small_20v5", "--heldout-layouts", "-1"])
    assert exc.value.code == 2


def test_compare_config_errors_name_the_key_with_a_did_you_mean() -> None:
    from train.compare import load_compare_config

    with pytest.raises(ConfigError) as exc:
        load_compare_config("compare_closed_loop_small", ["heldout_layout=3"])
    msg = str(exc.value)
    assert "unknown key 'heldout_layout'" in msg and "did you mean 'heldout_layouts'" in msg and "--set" in msg
    assert "Extra inputs" not in msg


def test_compare_cli_no_progress_and_the_resolved_scenario_in_config_yaml(tmp_path, capsys) -> None:
    import yaml

    from train.cli import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(dict(name="c", scenario="small_20v5", scenario_overrides=TINY, runs=2,
                                       controllers=[dict(label="stationary", spec="stationary")])))
    out = tmp_path / "out"
    assert main(["compare", "--config", str(cfg), "--out", str(out), "--no-progress"]) == 0
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["scenario"]["t_final"] == 6.0 and saved["scenario"]["mode"] == "P0"
