"""Hostile input to the simulator and its kernels: a clear error, never a crash or a silent wrong answer."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from dataclasses import replace

import pytest
import torch

from swarm_env import Simulator, load_scenario
from swarm_env.sim import kernels
from swarm_env.sim.kernels import native
from swarm_env.sim.model import Params
from swarm_env.sim.simulator import NonFiniteStateError

D64 = torch.float64


def _args(b=3, n=6, m=2, dtype=torch.float32):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(b, n, 3, generator=g, dtype=dtype) * 8
    s = torch.rand(b, m, 3, generator=g, dtype=dtype) * 8
    h = torch.zeros(b, 3, dtype=dtype)
    w = [torch.rand(b, k, generator=g, dtype=dtype) for k in (n, m, n, m)]
    return x, s, h, *w


P = Params.from_scenario(load_scenario("small_20v5"))


# -- 3. the native kernel checks every argument before any C call --------------------------------------
@pytest.mark.parametrize("which", range(7))
def test_each_mis_shaped_native_argument_raises_naming_it(which):
    args = list(_args())
    args[which] = args[which][:1]  # a batch of 1 where 3 are expected
    with pytest.raises(ValueError, match=native._INPUTS[which]):
        native.forward(P, *args)


@pytest.mark.parametrize("which", range(1, 7))
def test_mixed_dtypes_raise(which):
    args = list(_args())
    args[which] = args[which].double()
    with pytest.raises(ValueError, match="dtype"):
        native.forward(P, *args)


def test_meta_tensors_raise_instead_of_crashing():
    args = [t.to("meta") for t in _args()]
    with pytest.raises(ValueError, match="on meta"):
        native.forward(P, *args)


def test_backward_checks_the_output_gradients():
    ins = [t.contiguous() for t in _args()]
    with pytest.raises(ValueError, match="g_log_def"):
        native.backward(P, ins, None, None, torch.zeros(3, 5), None)


def test_an_empty_batch_needs_no_c_call():
    out = native.forward(P, *_args(b=0))
    assert [tuple(t.shape) for t in out] == [(0, 6, 3), (0, 6), (0, 2), (0,)]


_FUZZ = r"""
import sys, torch
from hypothesis import given, settings, strategies as st, HealthCheck
from swarm_env import load_scenario
from swarm_env.sim.kernels import native, torch_pairs
from swarm_env.sim.model import Params
P = Params.from_scenario(load_scenario("small_20v5"))
DT = [torch.float32, torch.float64, torch.float16, torch.int64]
shape = st.lists(st.integers(0, 4), min_size=0, max_size=4)

@st.composite
def tensor(draw):
    dims = tuple(draw(shape))
    t = torch.randn(tuple(d + 2 for d in dims), dtype=torch.float64) * 5 if draw(st.booleans()) else \
        torch.randn(dims, dtype=torch.float64) * 5
    if t.dim() and draw(st.booleans()):  # a strided view
        t = t[(slice(None, None, 2),) * t.dim()] if all(d > 0 for d in t.shape) else t
    return t.to(draw(st.sampled_from(DT)))

@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(st.lists(tensor(), min_size=7, max_size=7), st.booleans())
def fuzz(args, consistent):
    if consistent:  # mostly valid inputs of one batch and dtype, with strides
        b, n, m = (int(torch.randint(0, 4, ())) for _ in range(3))
        dt = torch.float32 if args[0].dtype == torch.float32 else torch.float64
        base = [torch.randn(b, n, 3), torch.randn(b, m, 3), torch.randn(b, 3), torch.rand(b, n), torch.rand(b, m),
                torch.rand(b, n), torch.rand(b, m)]
        args = [t.to(dt).transpose(0, -1).contiguous().transpose(0, -1) * 4 for t in base]
    try:
        got = native.forward(P, *args)
    except (ValueError, TypeError):
        return
    want = torch_pairs.forward(P, *args)[0]
    for g, w in zip(got, want):
        assert torch.allclose(g.double(), w.double(), rtol=1e-4, atol=1e-5), (g, w)

fuzz()
print("ok")
"""


def test_fuzzed_native_entry_points_raise_or_agree_never_crash():
    """Arbitrary shapes, strides and dtypes, in a subprocess: a crash fails the test, not the suite."""
    r = subprocess.run([sys.executable, "-c", _FUZZ], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, f"rc {r.returncode}: {r.stderr[-3000:]}"
    assert r.stdout.strip().endswith("ok")


# -- set_state: every field against the simulator's shapes and dtypes ----------------------------------
def test_set_state_refuses_a_mis_shaped_field():
    sim = Simulator(load_scenario("small_20v5"), 4, seed=0)
    st = sim.reset()
    for field, bad in (("hvu_pos", st.hvu_pos[:1]), ("defender_q", st.defender_q[:1]), ("attacker_q", st.attacker_q.double()),
                       ("step", st.step.float()), ("attacker_alive", st.attacker_alive.float())):
        with pytest.raises(ValueError, match=f"state.{field}"):
            sim.set_state(replace(st, **{field: bad}))
    with pytest.raises(ValueError, match="NaN"):
        sim.set_state(replace(st, attacker_pos=st.attacker_pos.clone().fill_(float("nan"))))
    assert sim.state is st  # nothing was taken over


# -- 4. far from the fight: no cancellation, and overflow is an error ---------------------------------
@pytest.mark.parametrize(("dtype", "far"), [(torch.float32, 1e7), (D64, 1e12)])
@pytest.mark.parametrize("use_native", [True, False])
def test_a_straggler_far_away_does_not_reach_the_hvu(dtype, far, use_native):
    old = kernels.use_native_kernel(use_native)
    try:
        sim = Simulator(load_scenario("small_20v5", mode="P2", t_final=1.0), 2, seed=0, dtype=dtype)
        att = sim.reset().attacker_pos.clone()
        att[:, 0, 0] = far
        sim.reset(seed=0, attacker_pos=att)
        h = sim.rollout()
    finally:
        kernels.use_native_kernel(old)
    assert torch.all(h.hvu_q[-1] == 1.0), h.hvu_q[-1]  # the swarm is 40 away: no fire reaches the HVU


def test_positions_beyond_range_are_refused_at_reset_and_in_step():
    sim = Simulator(load_scenario("small_20v5", t_final=1.0), 1, seed=0)
    att = sim.reset().attacker_pos.clone()
    att[0, 0, 0] = 2e19
    with pytest.raises(ValueError, match=r"attacker_pos.*float64"):
        sim.reset(seed=0, attacker_pos=att)
    sim.reset(seed=0)
    before = sim.state
    with pytest.raises(NonFiniteStateError, match="engagement"):
        sim.step(defender_pos=torch.full((1, 5, 3), 1e19))
    assert sim.state is before  # the overflowed state was never kept


# -- 5. auto decides by the work, not the head count -------------------------------------------------
def test_auto_keeps_all_pairs_for_a_dense_swarm_of_20000():
    sc = load_scenario("paper_100v25", n_attackers=20_000, n_defenders=25, t_final=0.1)
    auto = Simulator(sc, 1, seed=0)
    both = Simulator(sc.replace(interaction="all_pairs"), 1, seed=0)
    auto.reset(), both.reset()
    assert auto.interaction == "auto" and auto.interaction_path() == "all_pairs"
    times = []
    for sim in (auto, both):
        t0 = time.perf_counter()
        with torch.no_grad():
            sim.step()
        times.append(time.perf_counter() - t0)
    assert times[0] <= 2.0 * times[1] + 0.5, times  # within 2x of the all-pairs path (the best here)


# (a sparse large swarm taking the lists: tests/swarm_env/sim/test_neighbors.py::test_auto_selection_and_scenario_fields)


# -- 8. seeds and indices --------------------------------------------------------------------------------
def test_seeds_and_env_ids_of_the_wrong_kind_are_refused():
    sc = load_scenario("small_20v5")
    with pytest.raises(TypeError, match="seed must be an int"):
        Simulator(sc, 2, seed=1.5)
    with pytest.raises(TypeError, match="seed must be an int"):
        Simulator(sc, 2, seed="12")  # not the seeds 1 and 2
    with pytest.raises(TypeError, match="every seed must be an int"):
        Simulator(sc, 2, seed=[1, 2.0])
    sim = Simulator(sc, 2, seed=[3, 4])
    sim.reset()
    with pytest.raises(TypeError, match="env_ids"):
        sim.reset(env_ids=[0.5])
    with pytest.raises(ValueError, match="twice"):
        sim.reset(env_ids=[1, 1])
    sim.reset(env_ids=torch.tensor([1]))  # an integer tensor is fine


def test_an_action_tensor_that_requires_grad_is_read_as_its_value():
    from swarm_env.envs.hvu_defense_v0 import parallel_env

    env = parallel_env(scenario="small_20v5", compile=False)
    env.reset(seed=0)
    a = torch.zeros(3, requires_grad=True)
    obs, *_ = env.step({agent: a for agent in env.agents})
    assert set(obs) == set(env.agents)


def test_no_native_cache_means_no_crash(tmp_path):
    r = subprocess.run([sys.executable, "-c", textwrap.dedent("""
        from swarm_env import Simulator, load_scenario
        print(Simulator(load_scenario("small_20v5", t_final=0.2), 1, seed=0).rollout(reset=True).hvu_q[-1].item())
    """)], env={**os.environ, "SWARM_NO_NATIVE": "1"}, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and float(r.stdout) == 1.0, r.stderr
