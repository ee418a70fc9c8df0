"""The depth network of the teacher and the generator: its output range, its depth encoding
with the returns' mask, and the generator's dropout."""

from __future__ import annotations

import pytest
import torch

from model.stn import DepthNet, encode_depth

SIZES = [(64, 96), (70, 100)]  # a multiple of 32 and an odd size


@pytest.mark.parametrize("size", SIZES)
def test_depthnet_outputs_depth_in_range(size):
    net = DepthNet(
        18,
        width=8,
        stem_channels=4,
        decoder_channels=(4, 4, 8, 8, 16),
        min_depth=0.5,
        max_depth=80.0,
    ).eval()
    partial = torch.zeros(2, 1, *size)
    partial[:, :, 20:30, 30:40] = 12.0
    with torch.no_grad():
        out = net(torch.rand(2, 3, *size), partial)
    assert out[0].shape == (2, 1, *size)
    assert float(out[0].min()) >= 0.5 - 1e-4 and float(out[0].max()) <= 80.0 + 1e-3


def test_encode_depth_channels():
    d = torch.tensor([[[[0.0, 0.1, 100.0, 1000.0]]]])
    enc = encode_depth(d, 0.1, 100.0)
    assert enc.shape == (1, 2, 1, 4)
    assert enc[0, 1, 0].tolist() == [0.0, 1.0, 1.0, 1.0]
    assert enc[0, 0, 0].tolist() == pytest.approx([0.0, 0.0, 1.0, 1.0])


def test_encode_depth_mask_marks_the_returns_when_given():
    # A dense D_i^m: depth > 0 everywhere, one return among the four pixels.
    d = torch.tensor([[[[5.0, 10.0, 100.0, 50.0]]]])
    returns = torch.tensor([[[[0.0, 10.0, 0.0, 0.0]]]])
    enc = encode_depth(d, 0.1, 100.0, returns)
    assert enc[0, 1, 0].tolist() == [0.0, 1.0, 0.0, 0.0]
    # The depth channel still carries every pixel's depth, not only the return's.
    assert torch.equal(enc[0, 0], encode_depth(d, 0.1, 100.0)[0, 0])
    assert enc[0, 0, 0, 0] > 0


def test_depthnet_output_depends_on_the_returns_mask():
    torch.manual_seed(0)
    net = DepthNet(18, width=8, stem_channels=4, decoder_channels=(4, 4, 8, 8, 8)).eval()
    rgb, d = torch.rand(1, 3, 64, 96), 5 + 40 * torch.rand(1, 1, 64, 96)
    returns = torch.zeros_like(d)
    returns[..., 20:40, 30:60] = d[..., 20:40, 30:60]
    with torch.no_grad():
        plain, same = net(rgb, d)[0], net(rgb, d, torch.ones_like(d))[0]
        masked = net(rgb, d, returns)[0]
    assert torch.equal(plain, same)  # a mask of ones is "depth > 0" for a dense input
    assert not torch.allclose(plain, masked)


def test_generator_dropout_samples_differ_in_eval_mode_teacher_does_not():
    kw = {"width": 8, "stem_channels": 4, "decoder_channels": (4, 4, 8, 8, 16)}
    gen, teacher = DepthNet(**kw, dropout=0.3).eval(), DepthNet(**kw, dropout=0.0).eval()
    x, d = torch.rand(1, 3, 64, 64), torch.zeros(1, 1, 64, 64)
    with torch.no_grad():
        assert not torch.equal(gen(x, d)[0], gen(x, d)[0])
        assert torch.equal(teacher(x, d)[0], teacher(x, d)[0])
