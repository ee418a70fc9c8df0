"""ResNet-18 and ResNet-50 encoders, written here (torchvision is not available beside the pinned
torch) and initialised from scratch (nothing may download weights).

Layout follows He et al. 2016 and Monodepth2's `ResnetEncoder`: five feature maps at 1/2 (after
conv1/bn/relu), 1/4 (maxpool + layer1), 1/8, 1/16 and 1/32 of the input size. `width` is the
channel count of conv1 (64 in the paper's networks); smaller widths make the CPU presets
trainable on two cores with the same topology.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.errors import ModelError


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with an identity (or 1x1 projection) shortcut."""

    expansion = 1

    def __init__(self, cin: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        cout = planes * self.expansion
        self.conv1 = _conv3x3(cin, planes, stride)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, cout)
        self.bn2 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = _shortcut(cin, cout, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + self.shortcut(x))


class Bottleneck(nn.Module):
    """1x1 reduce, 3x3 (carrying the stride, as in torchvision's "ResNet v1.5"), 1x1 expand x4."""

    expansion = 4

    def __init__(self, cin: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        cout = planes * self.expansion
        self.conv1 = nn.Conv2d(cin, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = _conv3x3(planes, planes, stride)
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = _shortcut(cin, cout, stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + self.shortcut(x))


class _SubsampledPointwise(nn.Conv2d):
    """A 1x1 strided convolution computed as subsample, then 1x1 convolution: the same result
    and parameters. oneDNN's AVX-512 backward kernel of the strided 1x1 convolution writes out
    of bounds below 16 input channels (torch 2.13, channels-last inputs of a few thousand
    pixels), so narrow test and CPU networks take this path."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        sy, sx = self.stride
        return F.conv2d(x[:, :, ::sy, ::sx], self.weight, self.bias)


def _shortcut(cin: int, cout: int, stride: int) -> nn.Module:
    if stride == 1 and cin == cout:
        return nn.Identity()
    conv = _SubsampledPointwise if stride > 1 and cin < 16 else nn.Conv2d
    return nn.Sequential(conv(cin, cout, 1, stride=stride, bias=False), nn.BatchNorm2d(cout))


# Depth -> (block type, blocks per layer): the two variants the paper reports (Tab. 1, res18/res50).
ARCHITECTURES: dict[int, tuple[type[BasicBlock | Bottleneck], tuple[int, int, int, int]]] = {
    18: (BasicBlock, (2, 2, 2, 2)),
    50: (Bottleneck, (3, 4, 6, 3)),
}


class ResNetEncoder(nn.Module):
    """ResNet trunk returning the five Monodepth2 feature maps.

    Input (B, in_channels, H, W) -> list of 5 tensors at H/2, H/4, H/8, H/16, H/32 (ceil), with
    `num_ch_enc` channels: [w, w, 2w, 4w, 8w] for ResNet-18 and [w, 4w, 8w, 16w, 32w] for 50.
    The input is used as given (callers normalise; Monodepth2 subtracts 0.45 and divides by 0.225).
    """

    def __init__(self, num_layers: int = 18, in_channels: int = 3, width: int = 64) -> None:
        super().__init__()
        if num_layers not in ARCHITECTURES:
            raise ModelError(
                f"ResNet depth must be one of {sorted(ARCHITECTURES)}, got {num_layers}"
            )
        if width < 4 or width % 4:
            raise ModelError(f"ResNet width must be a positive multiple of 4, got {width}")
        block, counts = ARCHITECTURES[num_layers]
        self.conv1 = nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        layers, cin = [], width
        for i, n in enumerate(counts):
            planes = width * 2**i
            blocks = []
            for j in range(n):
                blocks.append(block(cin, planes, stride=2 if (i > 0 and j == 0) else 1))
                cin = planes * block.expansion
            layers.append(nn.Sequential(*blocks))
        self.layer1, self.layer2, self.layer3, self.layer4 = layers
        e = block.expansion
        self.num_ch_enc = [width, width * e, 2 * width * e, 4 * width * e, 8 * width * e]
        _init_weights(self)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]


def _init_weights(module: nn.Module) -> None:
    """He init for convolutions, BN at (1, 0), and the last BN of each residual branch at 0 so a
    from-scratch network starts close to identity blocks (Goyal et al. 2017), which trains more
    stably without ImageNet weights."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    for m in module.modules():
        if isinstance(m, BasicBlock):
            nn.init.zeros_(m.bn2.weight)
        elif isinstance(m, Bottleneck):
            nn.init.zeros_(m.bn3.weight)
