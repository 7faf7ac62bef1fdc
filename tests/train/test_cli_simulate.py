"""Smoke test of ``swarm simulate`` (the real command on a tiny budget)."""

from __future__ import annotations

import json

import pytest

from train.cli import main


def test_simulate_all_modes_writes_json_and_figure(tmp_path, capsys):
    out = tmp_path / "sim"
    rc = main(["simulate", "--scenario", "small_20v5", "--mode", "all", "--runs", "16", "--out", str(out),
               "--set", "t_final=5", "--set", "attacker_distance=6"])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["results"]) == {"P0", "P1", "P2", "P3"}
    p0 = res["results"]["P0"]
    h = p0["hvu_survival"]
    assert 0 <= h["lo"] <= h["mean"] <= h["hi"] <= 1
    assert p0["runs"] == 16 and res["results"]["P1"]["runs"] == 1
    assert res["curves"] == "curves.csv"
    assert len((out / "curves.csv").read_text().splitlines()) == 1 + 4 * 101  # header, 4 modes x 101 times
    assert (out / "survival.png").stat().st_size > 10_000
    for f in ("config.yaml", "command.txt", "versions.json"):
        assert (out / f).exists()
    table = capsys.readouterr().out
    assert "HVU survival at t_f" in table and "P3" in table


def test_simulate_bad_override_names_the_field(tmp_path, capsys):
    rc = main(["simulate", "--scenario", "small_20v5", "--out", str(tmp_path), "--set", "lamda_a=0.1"])
    assert rc == 2
    assert "lamda_a" in capsys.readouterr().err


def test_simulate_bad_set_syntax(tmp_path, capsys):
    assert main(["simulate", "--out", str(tmp_path), "--set", "t_final"]) == 2
    assert "KEY=VALUE" in capsys.readouterr().err


def test_simulate_unknown_mode_is_an_argparse_error(tmp_path):
    with pytest.raises(SystemExit):
        main(["simulate", "--mode", "P7", "--out", str(tmp_path)])
