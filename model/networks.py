"""All the networks a run trains, built from its config, and the generator's start from the
teacher's weights (paper §3.2)."""

from __future__ import annotations

import torch
from torch import nn

from model.config import TrainConfig
from model.pose import PoseNet
from model.ppg import Discriminator
from model.stagenorm import copy_running_to_stages, stage_norm
from model.stn import DepthNet


class LeadModels(nn.Module):
    """Teacher (STN), pose network, generator (PPG) and one discriminator per stage."""

    def __init__(self, cfg: TrainConfig) -> None:
        super().__init__()
        m, ext = cfg.model, cfg.extensions.model

        def depth_net(dropout: float, full_res_skip: bool) -> DepthNet:
            return DepthNet(
                num_layers=m.encoder_layers,
                width=m.encoder_width,
                stem_channels=m.stem_channels,
                decoder_channels=tuple(m.decoder_channels),
                scales=tuple(m.scales),
                min_depth=m.min_depth,
                max_depth=m.max_depth,
                dropout=dropout,
                init_depth=m.init_depth,
                full_res_skip=full_res_skip,
            )

        self.teacher = depth_net(0.0, False)
        self.generator = depth_net(m.dropout, ext.generator_full_res_skip)
        if ext.stage_norm:
            stage_norm(self.generator, m.n_stages)
        self.pose = PoseNet(
            m.pose_layers, width=m.pose_width, translation_scale=m.pose_translation_scale
        )
        self.discs = nn.ModuleList(
            [Discriminator(m.disc_width, m.min_depth, m.max_depth) for _ in range(m.n_stages)]
        )


def start_generator(models: LeadModels) -> None:
    """§3.2: the generator "shares the encoder and decoder structure and initialize[s] with the
    weight of teacher network". With `extensions.model.generator_full_res_skip` the decoder's last
    convolution has more input channels than the teacher's: the teacher's weights fill the
    channels they share and the full-resolution features' weights start at zero, so the
    generator's first output is still the teacher's."""
    state = dict(models.teacher.state_dict())
    own = models.generator.state_dict()
    for key, w in state.items():
        if own[key].shape != w.shape:  # the decoder's full-res stage: (out, in + full_skip, 3, 3)
            grown = torch.zeros_like(own[key])
            grown[:, : w.shape[1]] = w
            state[key] = grown
    # With `extensions.model.stage_norm` each stage's BatchNorm statistics start as the teacher's.
    state.update({k: v for k, v in own.items() if k not in state})
    models.generator.load_state_dict(state)
    copy_running_to_stages(models.generator)
