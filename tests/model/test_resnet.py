"""The ResNet encoder's feature pyramid at a couple of input sizes, and its narrow shortcut."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from model.errors import ModelError
from model.resnet import ResNetEncoder

SIZES = [(64, 96), (70, 100)]  # a multiple of 32 and an odd size


@pytest.mark.parametrize(
    ("layers", "channels"), [(18, [8, 8, 16, 32, 64]), (50, [8, 32, 64, 128, 256])]
)
@pytest.mark.parametrize("size", SIZES)
def test_resnet_feature_pyramid(layers, channels, size):
    enc = ResNetEncoder(layers, in_channels=5, width=8)
    feats = enc(torch.rand(2, 5, *size))
    assert enc.num_ch_enc == channels
    assert [f.shape[1] for f in feats] == channels
    h, w = size
    for k, f in enumerate(feats):
        # Each stride-2 stage rounds up (padding 1 or 3 with stride 2).
        eh, ew = h, w
        for _ in range(k + 1):
            eh, ew = (eh + 1) // 2, (ew + 1) // 2
        assert f.shape[-2:] == (eh, ew)


def test_a_narrow_resnet_shortcut_backpropagates_on_channels_last_input():
    # oneDNN's AVX-512 strided 1x1 backward kernel wrote out of bounds on this shape (8 input
    # channels, 48x160 channels-last): run in a child so a crash fails the test, not the suite.
    script = (
        "import torch; from model.resnet import ResNetEncoder; torch.set_num_threads(1)\n"
        "shortcut = ResNetEncoder(18, width=8).layer2[0].shortcut\n"
        "x = torch.rand(2, 8, 48, 160).to(memory_format=torch.channels_last)\n"
        "for _ in range(3):\n"
        "    shortcut(x.requires_grad_(True)).sum().backward()\n"
    )
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=120)
    assert run.returncode == 0, run.stderr.decode()[-500:]


def test_a_subsampled_pointwise_shortcut_is_the_strided_convolution():
    torch.manual_seed(0)
    strided = torch.nn.Conv2d(8, 16, 1, stride=2, bias=False)
    narrow = ResNetEncoder(18, width=8).layer2[0].shortcut[0]
    narrow.weight.data.copy_(strided.weight.data)
    x = torch.rand(2, 8, 15, 22)
    assert torch.allclose(narrow(x), strided(x), atol=1e-6)


def test_resnet_rejects_unknown_depth():
    with pytest.raises(ModelError, match="ResNet depth must be one of"):
        ResNetEncoder(34)
