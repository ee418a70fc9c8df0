"""The multi-scale depth decoder: shapes, its full-resolution skip, the disparity mapping."""

from __future__ import annotations

import pytest
import torch

from model.decoder import DepthDecoder, depth_to_disp, disp_to_depth
from model.resnet import ResNetEncoder

SIZES = [(64, 96), (70, 100)]  # a multiple of 32 and an odd size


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
