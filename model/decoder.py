"""U-Net depth decoder with multi-scale outputs (Monodepth2's `DepthDecoder`).

For i = 4..0: 3x3 conv + ELU, nearest x2 upsampling (to the size of the skip, so any input size
works, not only multiples of 32), concatenation with encoder skip i-1, 3x3 conv + ELU; at scales
0..3 a 3x3 conv + sigmoid gives a disparity map at 1/2^s of the input size. With `full_skip`
channels the last stage (i = 0) also concatenates a full-resolution feature map, the input level
of a U-Net, which Monodepth2's decoder has no skip from.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

DEFAULT_DECODER_CHANNELS = (16, 32, 64, 128, 256)


class ConvBlock(nn.Module):
    """Reflection-padded 3x3 convolution + ELU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3)
        self.pad = nn.ReflectionPad2d(1)
        self.act = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(self.pad(x)))


class DepthDecoder(nn.Module):
    """Encoder features (5 maps, `num_ch_enc` channels) -> {scale: (B, 1, H/2^s, W/2^s)} sigmoid
    disparities in (0, 1) for s in `scales`."""

    def __init__(
        self,
        num_ch_enc: list[int],
        scales: tuple[int, ...] = (0, 1, 2, 3),
        num_ch_dec: tuple[int, ...] = DEFAULT_DECODER_CHANNELS,
        init_disp: float | None = None,
        full_skip: int = 0,
    ) -> None:
        super().__init__()
        self.scales = tuple(scales)
        self.full_skip = int(full_skip)
        self.up0 = nn.ModuleList()
        self.up1 = nn.ModuleList()
        for i in range(4, -1, -1):
            cin = num_ch_enc[-1] if i == 4 else num_ch_dec[i + 1]
            self.up0.append(ConvBlock(cin, num_ch_dec[i]))
            skip = num_ch_enc[i - 1] if i > 0 else self.full_skip
            self.up1.append(ConvBlock(num_ch_dec[i] + skip, num_ch_dec[i]))
        heads = {s: nn.Conv2d(num_ch_dec[s], 1, 3) for s in self.scales}
        self.dispconv = nn.ModuleDict(
            {str(s): nn.Sequential(nn.ReflectionPad2d(1), conv) for s, conv in heads.items()}
        )
        if init_disp is not None:
            # Start the sigmoid at `init_disp` instead of 0.5 (= twice min_depth): a network
            # held to metric depth by the partial-depth loss otherwise spends its first
            # thousands of steps walking the logit from 0 to about -6.
            p = min(max(float(init_disp), 1e-4), 1 - 1e-4)
            for conv in heads.values():
                if conv.bias is not None:
                    nn.init.constant_(conv.bias, math.log(p / (1 - p)))

    def forward(
        self,
        features: list[torch.Tensor],
        out_size: tuple[int, int],
        full: torch.Tensor | None = None,
    ) -> dict[int, torch.Tensor]:
        """features: encoder outputs; out_size: (H, W) of the network input; full: the
        (B, full_skip, H, W) full-resolution features (required with full_skip, else ignored)."""
        if self.full_skip and (full is None or full.shape[1] != self.full_skip):
            got = None if full is None else tuple(full.shape)
            raise ValueError(
                f"the decoder takes ({self.full_skip}, H, W) full-res features, got {got}"
            )
        outputs: dict[int, torch.Tensor] = {}
        x = features[-1]
        for k, i in enumerate(range(4, -1, -1)):
            x = self.up0[k](x)
            size = features[i - 1].shape[-2:] if i > 0 else out_size
            x = F.interpolate(x, size=tuple(size), mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], dim=1)
            elif full is not None and self.full_skip:
                x = torch.cat([x, full], dim=1)
            x = self.up1[k](x)
            if i in self.scales:
                outputs[i] = torch.sigmoid(self.dispconv[str(i)](x))
        return outputs


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """Sigmoid output -> depth in [min_depth, max_depth] metres through a linear map of
    inverse depth (Monodepth2 `disp_to_depth`)."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


def depth_to_disp(depth: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """Inverse of `disp_to_depth`: depth (metres, > 0) -> the sigmoid-space disparity."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return (1.0 / depth.clamp_min(min_depth) - min_disp) / (max_disp - min_disp)
