"""One process's device and mixed precision (several processes: tests/model/test_train.py)."""

from __future__ import annotations

from contextlib import nullcontext

import pytest
import torch
from torch import nn

from model.distributed import autocast, average_gradients, setup_distributed, use_cuda
from model.errors import ModelError


def test_a_single_process_on_the_cpu():
    dist = setup_distributed("cpu")
    assert (dist.rank, dist.world, dist.device.type, dist.owns_group) == (0, 1, "cpu", False)
    assert not use_cuda("cpu")
    assert isinstance(autocast(dist.device, amp=True), nullcontext)  # autocast is CUDA only


def test_cuda_without_a_device_is_refused():
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    assert not use_cuda("auto")
    with pytest.raises(ModelError, match="no CUDA device"):
        use_cuda("cuda")


def test_one_process_keeps_its_gradients():
    net = nn.Linear(2, 1)
    net(torch.ones(1, 2)).sum().backward()
    grads = [p.grad.clone() for p in net.parameters()]
    average_gradients(net, world=1)
    assert all(torch.equal(g, p.grad) for g, p in zip(grads, net.parameters()))
