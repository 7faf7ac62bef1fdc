"""The vectorised NumPy peer of the benchmarks agrees with the loop-style reference in every mode."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))
from numpy_peer import check_against_reference

from swarm_env import load_scenario


@pytest.mark.parametrize("mode", ["P0", "P1", "P2", "P3"])
def test_numpy_peer_matches_reference(mode):
    sc = load_scenario("small_20v5", mode=mode)
    assert check_against_reference(sc, steps=30, into=300) < 1e-9


def test_numpy_peer_float32_close_to_reference():
    sc = load_scenario("small_20v5", mode="P2")
    assert check_against_reference(sc, steps=30, into=300, dtype=np.float32) < 1e-4
