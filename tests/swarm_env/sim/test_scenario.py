"""Scenario schema: names, YAML loading, overrides, and clear errors for bad values."""

from __future__ import annotations

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm_env import Scenario, ScenarioError, available_scenarios, load_scenario

RATES = ["lambda_a", "lambda_d", "alpha_cohesion", "alpha_repulsion", "k_leader", "damping"]
RANGES = ["sigma_a", "sigma_d", "d0", "d1", "s0", "r_min", "t_final", "dt", "defender_max_accel", "attacker_max_accel"]


def test_named_scenarios_match_model_md():
    assert {"paper_100v25", "paper_50v50", "small_20v5"} <= set(available_scenarios())
    a = load_scenario("paper_100v25")
    assert (a.n_attackers, a.n_defenders, a.sigma_d, a.lambda_d) == (100, 25, 3.0, 0.1)
    assert a.sigma_d / a.sigma_a == pytest.approx(1.5) and a.lambda_d / a.lambda_a == pytest.approx(2)
    b = load_scenario("paper_50v50")
    assert (b.n_attackers, b.n_defenders, b.lambda_d) == (50, 50, 0.05)
    assert b.sigma_a / b.sigma_d == pytest.approx(1.1)
    c = load_scenario("small_20v5")
    assert (c.n_attackers, c.n_defenders, c.sigma_d, c.lambda_d) == (20, 5, 3.0, 0.1)
    for sc in (a, b, c):  # the common block
        assert (sc.alpha_cohesion, sc.d0, sc.d1, sc.alpha_repulsion, sc.s0, sc.k_leader, sc.damping) == (0.5, 1, 6, 6, 3, 5, 5)
        assert (sc.attacker_max_accel, sc.r_min, sc.lambda_a, sc.sigma_a, sc.defender_max_accel) == (10, 0.05, 0.05, 2, 1)
        assert (sc.t_final, sc.dt, sc.mode, sc.hvu_pos, sc.n_steps) == (60, 0.05, "P2", (0, 0, 0), 1200)


def test_load_by_path_and_overrides(tmp_path):
    p = tmp_path / "mine.yaml"
    p.write_text(yaml.safe_dump({"n_attackers": 7, "n_defenders": 2, "lambda_a": "1e-2", "dt": "5e-2"}))
    sc = load_scenario(str(p), mode="P0", t_final=10)
    assert (sc.name, sc.n_attackers, sc.lambda_a, sc.dt, sc.mode, sc.n_steps) == ("mine", 7, 0.01, 0.05, "P0", 200)
    assert load_scenario(sc, n_attackers=3).n_attackers == 3
    assert sc.replace(mode="P3").mode == "P3" and sc.mode == "P0"  # frozen: replace makes a copy
    with pytest.raises(Exception):  # noqa: B017 (pydantic's frozen-instance error)
        sc.n_attackers = 5  # type: ignore[misc]


def test_yaml_scientific_notation_strings_are_numbers():
    raw = yaml.safe_load("lambda_a: 1e-3\nsigma_d: 3e0\nn_attackers: 2e1")
    assert isinstance(raw["lambda_a"], str)  # PyYAML's YAML 1.1 reading
    sc = load_scenario(None, **raw)
    assert (sc.lambda_a, sc.sigma_d, sc.n_attackers) == (0.001, 3.0, 20)


def test_unknown_key_is_named_with_suggestion():
    with pytest.raises(ScenarioError, match=r"unknown field 'lamda_a'.*did you mean 'lambda_a'"):
        load_scenario("small_20v5", lamda_a=0.1)


def test_unknown_scenario_name_lists_available():
    with pytest.raises(ScenarioError, match="small_20v5"):
        load_scenario("no_such_scenario")
    with pytest.raises(ScenarioError, match="does not exist"):
        load_scenario("missing.yaml")


@settings(max_examples=40)
@given(field=st.sampled_from(RATES + RANGES), value=st.floats(max_value=-1e-9, allow_nan=False, allow_infinity=False))
def test_negative_rate_or_range_names_field_and_value(field, value):
    with pytest.raises(ScenarioError) as err:
        load_scenario("small_20v5", **{field: value})
    msg = str(err.value)
    assert repr(field) in msg and "must be between" in msg and str(value) in msg


@settings(max_examples=30)
@given(field=st.sampled_from(RATES + RANGES + ["n_attackers"]),
       value=st.one_of(st.text(alphabet="abcxyz", min_size=1, max_size=5), st.booleans(), st.lists(st.integers(), max_size=2)))
def test_wrong_type_names_field(field, value):
    with pytest.raises(ScenarioError, match=repr(field)):
        load_scenario("small_20v5", **{field: value})


@given(n=st.one_of(st.integers(max_value=0), st.integers(min_value=1_000_001)))
def test_agent_counts_out_of_range(n):
    with pytest.raises(ScenarioError, match="n_attackers"):
        load_scenario("small_20v5", n_attackers=n)
    with pytest.raises(ScenarioError, match="n_defenders"):
        load_scenario("small_20v5", n_defenders=n - 1 if n <= 0 else n)


@given(lam=st.floats(0.5, 100.0), dt=st.floats(0.01, 1.0))
def test_rate_times_dt_above_one_is_rejected_naming_fields(lam, dt):
    kw = dict(lambda_a=lam, dt=dt, t_final=dt * 10)
    if lam * dt > 1:
        with pytest.raises(ScenarioError, match=r"max\(lambda_a, lambda_d\) \* dt"):
            load_scenario("small_20v5", **kw)
    else:
        assert load_scenario("small_20v5", **kw).lambda_a == lam


def test_other_consistency_errors():
    with pytest.raises(ScenarioError, match="t_final / dt"):
        load_scenario("small_20v5", t_final=1.0, dt=0.3)
    with pytest.raises(ScenarioError, match="mode"):
        load_scenario("small_20v5", mode="P4")
    with pytest.raises(ScenarioError, match="hvu_pos"):
        load_scenario("small_20v5", hvu_pos=[0, 1])
    with pytest.raises(ScenarioError, match="attacker_direction"):
        load_scenario("small_20v5", attacker_direction=[0, 0, 0])
    with pytest.raises(ScenarioError, match=r"not valid YAML|expected a mapping"):
        Scenario.from_yaml(__file__)  # a Python file is not a mapping of fields


def test_round_trip_through_dict():
    sc = load_scenario("paper_50v50", mode="P3")
    assert load_scenario(sc.to_dict()) == sc


# -- physical bounds (issue 14): no accepted value makes NaN, an overflow or a division by zero ------
BOUNDS = {  # field: (lowest, highest) accepted
    **{f: (0.0, 1e6) for f in RATES},
    **{f: (1e-6, 1e6) for f in ("d0", "d1", "s0", "r_min", "sigma_a", "sigma_d", "attacker_max_accel",
                                "defender_max_accel", "defender_max_speed")},
    **{f: (0.0, 1e6) for f in ("attacker_distance", "attacker_spread", "defender_radius", "neighbor_skin")},
    "t_final": (1e-6, 1e5), "dt": (1e-6, 100.0),
}


@pytest.mark.parametrize(("field", "value"), [
    ("damping", 1e100), ("alpha_cohesion", 1e100), ("d0", 1e100), ("attacker_distance", 1e100),
    ("d1", 1e-300), ("s0", 1e-300), ("r_min", 1e30), ("attacker_max_accel", 1e30), ("defender_max_speed", 1e30),
    ("t_final", 1e30), ("dt", 1e-300), ("hvu_pos", [1e30, 0, 0]), ("attacker_direction", [0, 1e300, 0]),
])
def test_values_that_used_to_make_nan_or_crash_are_rejected_with_their_range(field, value):
    with pytest.raises(ScenarioError) as err:
        load_scenario("small_20v5", **{field: value})
    msg = str(err.value)
    assert repr(field) in msg and "between" in msg


def test_too_many_physics_steps_are_rejected():
    with pytest.raises(ScenarioError, match="physics steps"):
        load_scenario("small_20v5", t_final=1e5, dt=1e-4)


def test_bounds_are_inclusive_and_the_shipped_scenarios_valid():
    names = available_scenarios()
    assert {"small_20v5", "paper_50v50", "paper_100v25"} <= set(names)
    for name in names:
        assert load_scenario(name).name == name
    for field, (lo, hi) in BOUNDS.items():
        for v in (lo, hi):
            if field in ("t_final", "dt"):
                continue  # bound together by whole steps, checked above
            fast = field in RATES[:2] and v == hi  # lambda = 1e6 needs dt <= 1e-6
            sc = load_scenario("small_20v5", **{field: v}, dt=1e-6 if fast else 0.05, t_final=1.0 if fast else 60.0)
            assert getattr(sc, field) == v, (field, v)  # the bound itself is accepted, as given


def _extreme(lo: float, hi: float):
    logs = st.floats(-6, 6).map(lambda e: 10.0**e)
    return st.one_of(st.sampled_from([lo, hi]), logs.filter(lambda v: lo <= v <= hi))


@settings(max_examples=25, deadline=None)
@given(data=st.data(), interaction=st.sampled_from(["all_pairs", "neighbor"]), mode=st.sampled_from(["P0", "P2"]))
def test_fuzz_accepted_scenarios_simulate_finite_or_fail_clearly(data, interaction, mode):
    """Any accepted value of any field (one or two at a time, at and inside the bounds): the
    simulator either gives a finite state or raises its clear NonFiniteStateError, never a NaN
    carried forward, an overflow or a division by zero."""
    import torch

    from swarm_env import Simulator
    from swarm_env.sim.simulator import NonFiniteStateError

    fields = data.draw(st.lists(st.sampled_from(sorted(set(BOUNDS) - {"t_final", "dt"})), min_size=1, max_size=2,
                                unique=True))
    over = {f: data.draw(_extreme(*BOUNDS[f]), label=f) for f in fields}
    try:
        sc = load_scenario("small_20v5", t_final=2.0, mode=mode, interaction=interaction, **over)
    except ScenarioError:
        return  # a consistency rule (e.g. max(lambda) * dt <= 1), named in the message
    sim = Simulator(sc, batch_size=2, seed=0)
    try:
        with torch.no_grad():
            hist = sim.rollout(n_steps=min(40, sc.n_steps), reset=True)
    except NonFiniteStateError as exc:
        assert "NaN or infinite" in str(exc)
        return
    final = hist.final
    for x in (final.attacker_pos, final.defender_pos, final.attacker_q, final.hvu_q):
        assert torch.isfinite(x).all()
