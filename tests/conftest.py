"""Test-wide settings."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    """Tests run many tiny tensors, where intra-op threading costs more than it gains (and on a
    loaded 2-core machine a parallel region can wait milliseconds for a descheduled thread)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
