"""One torch thread for the model tests: on a shared two-core machine a second thread mostly
waits on the other processes (and single-threaded CPU runs are bitwise reproducible)."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    yield
    torch.set_num_threads(before)
