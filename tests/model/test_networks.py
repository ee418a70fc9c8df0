"""Shapes of every network at a couple of input sizes."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from model.decoder import DepthDecoder, depth_to_disp, disp_to_depth
from model.errors import ModelError
from model.pose import PoseNet
from model.ppg import Discriminator
from model.resnet import ResNetEncoder
from model.stn import DepthNet, encode_depth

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


@pytest.mark.parametrize("size", SIZES)
def test_decoder_multiscale_outputs(size):
    enc = ResNetEncoder(18, 3, width=8)
    dec = DepthDecoder(enc.num_ch_enc, num_ch_dec=(4, 4, 8, 8, 16))
    with torch.no_grad():
        out = dec(enc(torch.rand(1, 3, *size)), out_size=size)
    assert sorted(out) == [0, 1, 2, 3]
    assert out[0].shape == (1, 1, *size)
    for s in (1, 2, 3):
        assert out[s].shape[-2:] == enc(torch.rand(1, 3, *size))[s - 1].shape[-2:]
        assert float(out[s].min()) >= 0 and float(out[s].max()) <= 1


def test_decoder_full_res_skip_reaches_the_output_pixel_by_pixel():
    enc = ResNetEncoder(18, 3, width=8)
    dec = DepthDecoder(enc.num_ch_enc, num_ch_dec=(4, 4, 8, 8, 16), full_skip=2).eval()
    x, full = torch.rand(1, 3, 64, 96), torch.zeros(1, 2, 64, 96)
    bumped = full.clone()
    bumped[0, :, 30, 40] = 1.0
    with torch.no_grad():
        feats = enc(x)
        a, b = dec(feats, (64, 96), full=full)[0], dec(feats, (64, 96), full=bumped)[0]
    changed = (a != b)[0, 0]
    ys, xs = torch.nonzero(changed, as_tuple=True)
    # Only the two full-resolution 3x3 convolutions see it: the pixel and its 5x5 surround.
    assert changed[30, 40]
    assert ys.min() >= 28 and ys.max() <= 32 and xs.min() >= 38 and xs.max() <= 42
    with pytest.raises(ValueError, match=r"\(2, H, W\) full-res features, got None"):
        dec(feats, (64, 96))


def test_disp_depth_roundtrip():
    d = torch.tensor([0.1, 1.0, 10.0, 100.0])
    assert torch.allclose(disp_to_depth(depth_to_disp(d, 0.1, 100.0), 0.1, 100.0), d, rtol=1e-5)
    assert float(disp_to_depth(torch.tensor(0.0), 0.1, 100.0)) == pytest.approx(100.0)
    assert float(disp_to_depth(torch.tensor(1.0), 0.1, 100.0)) == pytest.approx(0.1)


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


@pytest.mark.parametrize("size", SIZES)
def test_posenet_pair_output(size):
    net = PoseNet(18, width=8, hidden=16)
    aa, t = net(torch.rand(3, 3, *size), torch.rand(3, 3, *size))
    assert aa.shape == (3, 3) and t.shape == (3, 3)


@pytest.mark.parametrize("size", [(8, 8), (20, 33), (64, 96)])
def test_discriminator_any_size(size):
    disc = Discriminator(width=4)
    assert disc(torch.rand(2, 3, *size), torch.rand(2, 1, *size) * 50).shape == (2,)
