"""Shared fixtures of the RL tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """Tiny networks: one thread is fastest, and two spin badly on a loaded 2-core machine;
    `run_experiment` and its worker processes use one thread too."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
