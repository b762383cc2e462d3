"""Shared test setup."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """Run every test on one intra-op thread, restoring the setting afterwards.

    The tests use tiny tensors: on a shared 2-core machine extra threads only wait (runs were
    up to 25 times slower with two), and one thread makes the timings of the suite repeatable.
    """
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
