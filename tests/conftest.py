"""Test-wide settings."""

from __future__ import annotations

import contextlib
import os
import random

import numpy as np
import pytest
import torch

# The environments compile each decision by default (torch.compile: about a minute cold, seconds
# warm, per configuration). The suite builds hundreds of configurations, so it runs them eagerly;
# subprocesses (CLI tests) inherit the switch. The tests of compilation itself remove it with the
# ``compile_enabled`` fixture and pass compile=True or rely on the default.
os.environ.setdefault("SWARM_NO_COMPILE", "1")


@pytest.fixture
def compile_enabled(monkeypatch):
    """Compilation on for this test (SWARM_NO_COMPILE removed; restored afterwards), the first compiled
    decision waiting for its build (SWARM_COMPILE_WAIT=1; the tests of the background build remove it)."""
    monkeypatch.delenv("SWARM_NO_COMPILE", raising=False)
    monkeypatch.setenv("SWARM_COMPILE_WAIT", "1")


@pytest.fixture(autouse=True, scope="session")
def _native_libraries_built():
    """Both native libraries built before the first test (in the foreground: 15-25 s on a machine
    whose cache is empty, nothing otherwise). An environment builds a missing library in the
    background and runs the torch step meanwhile; in the suite that would make results depend on
    which tests ran first. The tests of the background build use their own cache folder."""
    from swarm_env.sim.kernels import native

    if native._compiler() is not None and not os.environ.get("SWARM_NO_NATIVE"):
        for prefix in native.LIBRARIES:
            with contextlib.suppress(RuntimeError):  # a broken compiler: the tests of the fallback say so
                native.build(prefix)
    yield


@pytest.fixture(autouse=True)
def _native_builds_in_foreground():
    """Each test starts with the default build policy (environments turn background builds on for the
    rest of their process)."""
    from swarm_env.sim.kernels import native

    old = native.build_in_background(False)
    yield
    native.build_in_background(old)


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Tests run many tiny tensors, where intra-op threading costs more than it gains (and on a
    loaded 2-core machine a parallel region can wait milliseconds for a descheduled thread)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def _global_rng_states() -> tuple:
    return torch.get_rng_state(), np.random.get_state(), random.getstate()  # noqa: NPY002


@pytest.fixture
def global_rngs_untouched():
    """A context manager: seeds the global numpy, ``random`` and torch generators, runs the block
    and asserts that it left all three states exactly as they were (nothing drew from them)."""

    @contextlib.contextmanager
    def untouched(seed: int = 123):
        np.random.seed(seed)  # noqa: NPY002 (the global generators are the point)
        random.seed(seed)
        torch.manual_seed(seed)
        t_state, (kind, keys, pos, gauss, cached), py_state = _global_rng_states()
        yield
        t_after, (kind2, keys2, pos2, gauss2, cached2), py_after = _global_rng_states()
        assert torch.equal(t_after, t_state), "the block drew from torch's global generator"
        assert (kind2, pos2, gauss2, cached2) == (kind, pos, gauss, cached) and np.array_equal(keys2, keys), (
            "the block drew from numpy's global generator")
        assert py_after == py_state, "the block drew from random's global generator"

    return untouched
