"""One rule for every face (issue 14, item 10) and no NaN carried forward (item 8).

Seeds: None or an integer >= 0 (Python int or numpy integer) on the ParallelEnv, the Gymnasium
env and the VecEnv; booleans, floats, strings and negative numbers are rejected. ``reset``'s
options: a dict or None. Actions: real numbers only (complex, strings, booleans rejected, never
cast), and a rejected action leaves the environment where it was.
"""

from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import replace

import gymnasium as gym
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import swarm_env  # noqa: F401 (registers the ids)
from swarm_env import Simulator, load_scenario
from swarm_env.envs.hvu_defense_v0 import parallel_env
from swarm_env.envs.vec_env import make_vec_env
from swarm_env.files import read_npz
from swarm_env.validation import as_real_array, check_options, check_seed

KW = {"scenario": "small_20v5", "t_final": 5.0}
BAD_SEEDS = [True, False, np.bool_(True), 1.5, 3.0, "3", -1, np.int64(-2), [3]]
GOOD_SEEDS = [0, 3, np.int64(3), np.uint8(3), 2**40]


def _faces():
    return {
        "parallel": lambda seed, **kw: parallel_env(**KW).reset(seed=seed, **kw),
        "gymnasium": lambda seed, **kw: gym.make("swarm_env/HVUDefense-v0", **KW).reset(seed=seed, **kw),
        "vec_env": lambda seed, **kw: make_vec_env(n_envs=2, **KW).seed(seed),
    }


@pytest.mark.parametrize("face", ["parallel", "gymnasium", "vec_env"])
@pytest.mark.parametrize("seed", BAD_SEEDS, ids=repr)
def test_every_face_rejects_the_same_seeds(face, seed):
    with pytest.raises((TypeError, ValueError), match="seed must be an int >= 0 or None"):
        _faces()[face](seed)


@pytest.mark.parametrize("face", ["parallel", "gymnasium", "vec_env"])
def test_every_face_accepts_python_and_numpy_integers_alike(face):
    outs = [_faces()[face](s) for s in (3, np.int64(3))]
    if face == "vec_env":
        assert outs[0] == outs[1]
    else:
        a, b = (o[0] for o in outs)
        a, b = (a, b) if face == "gymnasium" else (a["defender_0"], b["defender_0"])
        assert np.array_equal(a, b)
    for s in GOOD_SEEDS:
        assert check_seed(s) == int(s)


@pytest.mark.parametrize("face", ["parallel", "gymnasium"])
def test_reset_options_must_be_a_dict_or_none(face):
    with pytest.raises(TypeError, match="options must be a dict or None"):
        _faces()[face](0, options=5)
    _faces()[face](0, options={})
    _faces()[face](0, options=None)
    assert check_options({"a": 1}) == {"a": 1}


BAD_ACTIONS = [
    ("complex", lambda shape: np.full(shape, 0.5 + 1j)),
    ("complex list", lambda shape: np.full(shape, 0.5 + 0j).tolist()),
    ("strings", lambda shape: np.full(shape, "0.5").tolist()),
    ("numpy strings", lambda shape: np.full(shape, "0.5")),
    ("bools", lambda shape: np.ones(shape, dtype=bool)),
    ("bool list", lambda shape: np.ones(shape, dtype=bool).tolist()),
    ("objects", lambda shape: np.full(shape, None)),
]


@pytest.mark.parametrize(("kind", "make"), BAD_ACTIONS, ids=[k for k, _ in BAD_ACTIONS])
def test_every_face_rejects_non_real_actions_and_stays_put(kind, make):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a cast with a ComplexWarning is not a rejection
        pz = parallel_env(**KW)
        pz.reset(seed=0)
        with pytest.raises(ValueError, match="real numbers"):
            pz.step({a: make((3,)) for a in pz.agents})
        ge = gym.make("swarm_env/HVUDefense-v0", **KW).unwrapped
        ge.reset(seed=0)
        with pytest.raises(ValueError, match="real numbers"):
            ge.step(make(ge.action_space.shape))
        ve = make_vec_env(n_envs=2, **KW)
        ve.reset()
        with pytest.raises(ValueError, match="real numbers"):
            ve.step(make((ve.num_envs, 3)))
    for sim in (pz.simulator, ge.simulator, ve.simulator):
        assert int(sim.state.step.max()) == 0  # the rejected step did not run


def test_vec_env_step_none_says_so():
    ve = make_vec_env(n_envs=2, **KW)
    ve.reset()
    with pytest.raises(ValueError, match="actions is None"):
        ve.step(None)
    obs, *_ = ve.step(np.zeros((ve.num_envs, 3), dtype=np.float32))  # and it still steps
    assert obs.shape[0] == ve.num_envs


_elements = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32), st.integers(-5, 5), st.booleans(),
                      st.complex_numbers(max_magnitude=2), st.text(max_size=3), st.none())


@settings(max_examples=40, deadline=None)
@given(data=st.data(), as_numpy=st.booleans())
def test_fuzz_actions_are_used_exactly_when_real_and_finite(data, as_numpy):
    """Any action on the Gymnasium face: a finite real (3 M,) vector is stepped; anything else
    is a ValueError and the engagement does not move. Never a warning, never another exception."""
    env = _fuzz_env()
    env.reset(seed=0)
    m3 = env.action_space.shape[0]
    size = data.draw(st.sampled_from([m3, m3, m3, 0, 3, m3 + 1]), label="size")
    values = data.draw(st.lists(_elements, min_size=size, max_size=size), label="values")
    real = size == m3 and all(isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)
                              for v in values)
    action = values
    if as_numpy:
        try:
            action = np.asarray(values)
        except (TypeError, ValueError):
            pass
        else:  # numpy has already made its casts (True -> 1 in an int array): judge the array
            real = ((action.shape == (m3,) and action.dtype.kind in "iuf")
                    or (action.dtype.kind == "O" and real)) and bool(np.isfinite(action.astype(float)).all())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        if real:
            env.step(action)
            assert int(env.simulator.state.step.max()) > 0
        else:
            with pytest.raises(ValueError):
                env.step(action)
            assert int(env.simulator.state.step.max()) == 0


_FUZZ_ENV = []


def _fuzz_env():
    if not _FUZZ_ENV:
        _FUZZ_ENV.append(gym.make("swarm_env/HVUDefense-v0", **KW).unwrapped)
    return _FUZZ_ENV[0]


def test_real_array_rule():
    assert as_real_array([1, 2.5, np.float32(3)]).dtype == np.float64
    for bad in ([1j], ["1"], [True], None, "abc", {"a": 1}):
        with pytest.raises(ValueError, match="real numbers"):
            as_real_array(bad)


def test_read_npz_never_suggests_pickle(tmp_path):
    np.save(tmp_path / "obj.npy", np.array([object()], dtype=object), allow_pickle=True)
    import zipfile

    with zipfile.ZipFile(tmp_path / "obj.npz", "w") as z:
        z.write(tmp_path / "obj.npy", "a.npy")
    with pytest.raises(ValueError, match="pickled Python objects, which are never loaded"):
        read_npz(tmp_path / "obj.npz")


# -- item 8: the simulator raises instead of carrying NaN forward -------------------------------------
@pytest.mark.parametrize("path", ["step_many", "rollout", "decide"])
def test_a_non_finite_state_is_a_clear_error(path):
    from swarm_env.sim.simulator import NonFiniteStateError

    sim = Simulator(load_scenario("small_20v5", t_final=5.0), batch_size=3, seed=0)
    st0 = sim.reset()
    pos = st0.attacker_pos.clone()
    # set_state refuses a NaN (tests/swarm_env/sim/test_hardening_sim.py): one that appears in the
    # simulator's own state afterwards (here written into its tensor in place) is caught by the step
    sim.set_state(replace(st0, attacker_pos=pos))
    sim.state.attacker_pos[1, 4, 0] = float("nan")
    with pytest.raises(NonFiniteStateError, match=r"engagement\(s\) \[1\] became NaN or infinite"):
        if path == "step_many":
            sim.step_many(None, n=2)
        elif path == "decide":
            sim.decide(None, 2, lambda before, after: (after.t,))
        else:
            with torch.no_grad():
                sim.rollout(n_steps=3)
