"""The pose network's output on frame pairs."""

from __future__ import annotations

import pytest
import torch

from model.pose import PoseNet

SIZES = [(64, 96), (70, 100)]  # a multiple of 32 and an odd size


@pytest.mark.parametrize("size", SIZES)
def test_posenet_pair_output(size):
    net = PoseNet(18, width=8, hidden=16)
    aa, t = net(torch.rand(3, 3, *size), torch.rand(3, 3, *size))
    assert aa.shape == (3, 3) and t.shape == (3, 3)
