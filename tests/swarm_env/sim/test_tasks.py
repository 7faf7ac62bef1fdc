"""Task distributions: draws named by seeds, disjoint training and held-out streams, clear errors."""

from __future__ import annotations

import pytest
import torch

from swarm_env.sim import rng
from swarm_env.sim.tasks import Task, TaskError, parse_seed_list, training_only

TASK = dict(name="t", scenario="small_20v5", attackers=[5, 9], defenders=3, azimuth=[-40, 40], elevation=[-10, 10],
            distance=[20, 30], spread=[4, 6], defender_radius=6.0, params={"lambda_a": [0.04, 0.06]},
            overrides={"t_final": 5.0})


def test_a_draw_is_a_pure_function_of_its_seeds_and_lies_in_the_ranges():
    task = Task(TASK, suite="s")
    a, b = task.draw(1_000_000, 1_000_000), task.draw(1_000_000, 1_000_000)
    assert a.scenario == b.scenario and a.values == b.values
    for x, y in zip(a.layout(), b.layout()):
        assert torch.equal(x, y)
    draws = task.heldout_draws(12)
    ns = {d.scenario.n_attackers for d in draws}
    assert ns <= set(range(5, 10)) and len(ns) > 1
    assert all(0.04 <= d.scenario.lambda_a <= 0.06 and 20 <= d.scenario.attacker_distance <= 30 for d in draws)
    att, dfd = draws[0].layout()
    assert att.shape == (draws[0].scenario.n_attackers, 3) and dfd.shape == (3, 3)
    # another suite or task name: another distribution of the same seeds
    assert Task(TASK, suite="other").draw(1_000_000, 1_000_000).values != a.values


def test_defenders_face_the_sector_not_the_draws_approach():
    task = Task(TASK)
    d1, d2 = task.draw(1_000_000, 1_000_005), task.draw(1_000_001, 1_000_005)
    assert d1.values["azimuth"] != d2.values["azimuth"]
    assert torch.equal(d1.layout()[1], d2.layout()[1])  # the defence does not know where the swarm comes from
    facing = Task({**TASK, "defender_facing": "approach"})
    e1, e2 = facing.draw(1_000_000, 1_000_005), facing.draw(1_000_001, 1_000_005)
    assert not torch.equal(e1.layout()[1], e2.layout()[1])


def test_training_and_heldout_draws_come_from_disjoint_seed_streams():
    task = Task(TASK)
    train = task.training_draws(50)
    held = task.heldout_draws(50)
    assert not any(d.heldout for d in train) and all(d.heldout for d in held)
    assert {(d.param_seed, d.layout_seed) for d in train}.isdisjoint({(d.param_seed, d.layout_seed) for d in held})
    assert max(d.layout_seed for d in train) < rng.HELDOUT_LAYOUT_BASE <= min(d.layout_seed for d in held)
    assert training_only(train, "trainer") == train
    # nothing that builds a controller can take a held-out draw
    with pytest.raises(TaskError, match="held-out draws"):
        training_only(train[:3] + held[:1], "trainer")
    with pytest.raises(TaskError, match="must both be training"):
        task.draw(1_000, 1_000_000)
    with pytest.raises(TaskError, match="seeds >= 1000"):
        task.draw(5, 5)
    with pytest.raises(ValueError, match="held-out range"):
        task.training_draws(10, offset=100)


def test_named_draws_zip_and_broadcast():
    task = Task(TASK)
    ds = task.draws([1_000_000], parse_seed_list("1000000-1000002"))
    assert [(d.param_seed, d.layout_seed) for d in ds] == [(1_000_000, s) for s in (1_000_000, 1_000_001, 1_000_002)]
    with pytest.raises(TaskError, match="same length"):
        task.draws([1_000_000, 1_000_001], [1_000_000, 1_000_001, 1_000_002])


@pytest.mark.parametrize("change, match", [
    ({"bogus": 1}, "unknown field"),
    ({"attackers": [9, 5]}, "lo <= hi"),
    ({"attackers": [5.5, 9]}, "whole numbers"),
    ({"distance": "far"}, "a number or"),
    ({"params": {"n_attackers": 5}}, "task's own fields"),
    ({"params": {"nonsense": 1.0}}, "not a scenario field"),
    ({"params": {"lambda_a": [-1.0, 0.1]}}, "lower ends"),
    ({"defender_facing": "north"}, "sector"),
    ({"elevation": [-100, 0]}, "elevation"),
])
def test_bad_tasks_name_the_field(change, match):
    with pytest.raises(TaskError, match=match):
        Task({**TASK, **change})


def test_parse_seed_list():
    assert parse_seed_list("3,5-7, 9") == [3, 5, 6, 7, 9]
    for bad in ("", "a", "7-5", "1-999999"):
        with pytest.raises(TaskError, match="seeds"):
            parse_seed_list(bad, "--layout-seeds")
