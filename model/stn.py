"""STN, the self-supervised teacher network (paper §3.2), and the depth network it shares with
the PPG generator.

Paper §3.2: "since the effective region of partial depth map is small, if we directly concatenate
the RGB and the partial depth map, the value distribution of final depth map is uneven and not
smooth, to avoid this problem, we first extract features of the RGB and the partial depth map
separately and concatenate the features as the input of Unet." Read literally: two small
full-resolution feature extractors (one for RGB, one for depth), whose outputs are concatenated
and fed to the U-Net (a ResNet encoder with 2*C input channels + the multi-scale decoder).
The generator "shares the encoder and decoder structure and initialize[s] with the weight of
teacher network", so both are a `DepthNet`; the generator adds dropout on the concatenated input
features (paper §3.3, "we introduce some noise to the input feature by randomly dropping out").
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from model.decoder import DEFAULT_DECODER_CHANNELS, DepthDecoder, depth_to_disp, disp_to_depth
from model.resnet import ResNetEncoder


def encode_depth(
    depth: torch.Tensor,
    min_depth: float,
    max_depth: float,
    returns: torch.Tensor | None = None,
) -> torch.Tensor:
    """Depth (B, 1, H, W) metres, 0 = no measurement -> (B, 2, H, W) network input: log depth
    mapped to [0, 1] over [min_depth, max_depth] where measured (0 elsewhere), and the validity
    mask. The log keeps 3 m and 200 m returns in one usable range, and the mask tells a measured
    far point from "no point".

    returns: (B, 1, H, W) metres, 0 = none, or None. Given, the mask channel marks its returns
    instead of depth > 0 (`model.generator_return_mask`): the generator's D_i^m is dense, so
    "depth > 0" is 1 everywhere and cannot tell a LiDAR return from the scaled teacher."""
    valid = (depth > 0).to(depth.dtype)
    d = depth.clamp(min_depth, max_depth)
    logd = torch.log(d / min_depth) / math.log(max_depth / min_depth)
    mask = valid if returns is None else (returns > 0).to(depth.dtype)
    return torch.cat([logd * valid, mask], dim=1)


def normalise_rgb(rgb: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] -> the Monodepth2 encoder normalisation (x - 0.45) / 0.225."""
    return (rgb - 0.45) / 0.225


class FeatureStem(nn.Module):
    """Two 3x3 conv + BN + ReLU layers at full resolution: (B, cin, H, W) -> (B, cout, H, W)."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class DepthNet(nn.Module):
    """RGB + depth -> multi-scale depth.

    forward(rgb (B, 3, H, W) in [0, 1], depth (B, 1, H, W) metres with 0 = none) ->
    {scale s: depth (B, 1, H/2^s, W/2^s) metres in [min_depth, max_depth]}.
    `dropout` > 0 drops input features with F.dropout(training=True) whatever the module mode:
    the generator's noise, kept on at test time for sampling (paper §3.3, "While testing, we
    still enable the function of dropping out"). `full_res_skip` also feeds those (dropped-out)
    features to the decoder's full-resolution stage (`DepthDecoder` full_skip).
    forward's `returns` ((B, 1, H, W) metres, 0 = none) replaces the depth input's mask channel
    by the returns' (`encode_depth`).
    """

    def __init__(
        self,
        num_layers: int = 18,
        width: int = 64,
        stem_channels: int = 16,
        decoder_channels: tuple[int, ...] = DEFAULT_DECODER_CHANNELS,
        scales: tuple[int, ...] = (0, 1, 2, 3),
        min_depth: float = 0.1,
        max_depth: float = 100.0,
        dropout: float = 0.0,
        init_depth: float | None = None,
        full_res_skip: bool = False,
    ) -> None:
        super().__init__()
        self.min_depth, self.max_depth, self.dropout = (
            float(min_depth),
            float(max_depth),
            float(dropout),
        )
        self.rgb_stem = FeatureStem(3, stem_channels)
        self.depth_stem = FeatureStem(2, stem_channels)
        self.encoder = ResNetEncoder(num_layers, in_channels=2 * stem_channels, width=width)
        init_disp = (
            None
            if init_depth is None
            else float(depth_to_disp(torch.tensor(init_depth), min_depth, max_depth))
        )
        self.decoder = DepthDecoder(
            self.encoder.num_ch_enc,
            scales=scales,
            num_ch_dec=decoder_channels,
            init_disp=init_disp,
            full_skip=2 * stem_channels if full_res_skip else 0,
        )

    def forward(
        self, rgb: torch.Tensor, depth: torch.Tensor, returns: torch.Tensor | None = None
    ) -> dict[int, torch.Tensor]:
        feats = torch.cat(
            [
                self.rgb_stem(normalise_rgb(rgb)),
                self.depth_stem(encode_depth(depth, self.min_depth, self.max_depth, returns)),
            ],
            dim=1,
        )
        if self.dropout > 0:
            feats = F.dropout(feats, p=self.dropout, training=True)
        disps = self.decoder(self.encoder(feats), out_size=tuple(rgb.shape[-2:]), full=feats)
        return {s: disp_to_depth(d, self.min_depth, self.max_depth) for s, d in disps.items()}
