"""Training tests run single-threaded: the machine is shared, and oversubscribed
OpenMP threads make tiny steps tens of times slower than one thread."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
