"""Pose network on frame pairs (Monodepth2's "separate_resnet" / "pairs" PoseNet).

A ResNet on the 6-channel pair [earlier, later] in temporal order, then a small decoder:
1x1 squeeze to 256, two 3x3 convs + ReLU, 1x1 to 6 values, spatial mean, x0.01 (Monodepth2's
`PoseDecoder`, which keeps the initial motions small). The translation's factor is a parameter:
Monodepth2's depth has no scale and 0.01 suits it, but the teacher's depth is metric (the
partial-depth loss), so translations are metres (about 1 m per frame when driving at 10 Hz),
and a from-scratch network needs hundreds of steps to grow its output to that through x0.01.
"""

from __future__ import annotations

import torch
from torch import nn

from model.geometry import pose_to_matrix
from model.resnet import ResNetEncoder


class PoseNet(nn.Module):
    """(B, 3, H, W) x 2 images in [0, 1], temporal order -> axis-angle (B, 3), translation (B, 3)
    of the motion from the earlier camera to the later one, in the encoder's (unknown) scale."""

    def __init__(
        self,
        num_layers: int = 18,
        width: int = 64,
        hidden: int = 256,
        translation_scale: float = 0.01,
    ) -> None:
        super().__init__()
        self.translation_scale = float(translation_scale)
        self.encoder = ResNetEncoder(num_layers, in_channels=6, width=width)
        cin = self.encoder.num_ch_enc[-1]
        self.decoder = nn.Sequential(
            nn.Conv2d(cin, hidden, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(hidden, 6, 1),
        )

    def forward(
        self, earlier: torch.Tensor, later: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        x = (torch.cat([earlier, later], dim=1) - 0.45) / 0.225
        out = self.decoder(self.encoder(x)[-1]).mean(dim=(2, 3))
        return out[:, :3] * 0.01, out[:, 3:] * self.translation_scale


def relative_poses(
    posenet: PoseNet, prev: torch.Tensor, cur: torch.Tensor, nxt: torch.Tensor
) -> dict[int, tuple[torch.Tensor, torch.Tensor, bool]]:
    """The pose parameters of the t-1 and t+1 frames: {offset: (axis_angle, translation, invert)}.

    Each pair goes in temporal order ([t-1, t] and [t, t+1]); the t-1 transform is inverted
    (Monodepth2 `predict_poses`). Build the matrices with `pose_to_matrix`, after scaling the
    translation where needed (PPG, paper Eq. t-hat = t * s).
    """
    aa_p, t_p = posenet(prev, cur)
    aa_n, t_n = posenet(cur, nxt)
    return {-1: (aa_p, t_p, True), 1: (aa_n, t_n, False)}


def pose_matrices(
    poses: dict[int, tuple[torch.Tensor, torch.Tensor, bool]],
    translation_scale: torch.Tensor | float = 1.0,
) -> dict[int, torch.Tensor]:
    """{offset: T_src_tgt (B, 4, 4)} with every translation multiplied by `translation_scale`
    (a float or a (B,) tensor)."""
    out = {}
    for k, (aa, t, inv) in poses.items():
        s = translation_scale
        if isinstance(s, torch.Tensor):
            s = s.view(-1, 1)
        out[k] = pose_to_matrix(aa, t * s, invert=inv)
    return out
