"""Per-stage BatchNorm statistics for the PPG generator, which one network runs at every stage
(`extensions.model.stage_norm`).

In training each of the generator's stage forwards normalises with its own batch's statistics,
and a stage crop of the whole image holds other depths and textures than the footprint-sized crop
of stage 1. nn.BatchNorm2d keeps one running mean and variance, an average over all the stages'
calls, so at test time every stage would be normalised with statistics that are not its own,
and the generator's output at the returns it is given drifts with the stage's crop size.
`StageBatchNorm2d` keeps one set of running statistics per stage; the stage each forward belongs
to is set with `set_stage`. Training, which normalises with batch statistics, is unchanged.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from model.errors import ModelError


class StageBatchNorm2d(nn.BatchNorm2d):
    """nn.BatchNorm2d with running statistics per stage: stage_mean, stage_var (n_stages, C) and
    stage_batches (n_stages,) batches seen. With `stage` None it is a plain nn.BatchNorm2d; with
    a stage it normalises with that stage's batch statistics in training (updating its running
    ones with `momentum`, or their cumulative average with momentum None) and with that stage's
    running statistics in eval mode. It needs `track_running_stats` (the default)."""

    stage_mean: torch.Tensor
    stage_var: torch.Tensor
    stage_batches: torch.Tensor
    running_mean: torch.Tensor
    running_var: torch.Tensor

    def __init__(self, num_features: int, n_stages: int, **kwargs: Any) -> None:
        super().__init__(num_features, **kwargs)
        self.register_buffer("stage_mean", torch.zeros(n_stages, num_features))
        self.register_buffer("stage_var", torch.ones(n_stages, num_features))
        self.register_buffer("stage_batches", torch.zeros(n_stages, dtype=torch.long))
        self.stage: int | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.stage is None:
            return super().forward(x)
        i = self.stage
        if self.training:
            self.stage_batches[i] += 1
            m = self.momentum
            factor = 1.0 / float(self.stage_batches[i]) if m is None else m
            # Integer indexing gives views, so F.batch_norm updates the buffers in place.
            return F.batch_norm(
                x, self.stage_mean[i], self.stage_var[i], self.weight, self.bias,
                True, factor, self.eps,
            )  # fmt: skip
        return F.batch_norm(
            x, self.stage_mean[i], self.stage_var[i], self.weight, self.bias, False, 0.0, self.eps
        )


def stage_norm(module: nn.Module, n_stages: int) -> nn.Module:
    """Replace every nn.BatchNorm2d inside `module` by a StageBatchNorm2d with the same affine
    weights and running statistics, copied into every stage (so outputs are unchanged until the
    stages' statistics are gathered). In place; returns `module`."""
    for name, child in list(module.named_children()):
        if isinstance(child, nn.BatchNorm2d) and not isinstance(child, StageBatchNorm2d):
            if child.running_mean is None:
                raise ModelError(f"{name}: per-stage statistics need tracked running statistics")
            new = StageBatchNorm2d(
                child.num_features,
                n_stages,
                eps=child.eps,
                momentum=child.momentum,
                affine=child.affine,
                track_running_stats=child.track_running_stats,
            ).to(child.running_mean.device)
            new.load_state_dict(child.state_dict(), strict=False)
            new.train(child.training)
            copy_running_to_stages(new)
            setattr(module, name, new)
        else:
            stage_norm(child, n_stages)
    return module


def copy_running_to_stages(module: nn.Module) -> None:
    """Every StageBatchNorm2d in `module`: each stage's running statistics := the shared ones
    (a generator that starts from the teacher's weights starts from its statistics too)."""
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, StageBatchNorm2d):
                m.stage_mean.copy_(m.running_mean.expand_as(m.stage_mean))
                m.stage_var.copy_(m.running_var.expand_as(m.stage_var))
                m.stage_batches.zero_()


def set_stage(module: nn.Module, stage: int | None) -> None:
    """The 0-based stage (or None: the shared statistics) of every StageBatchNorm2d in `module`;
    a no-op for a generator that is not an nn.Module (a plain function of (rgb, depth))."""
    if not isinstance(module, nn.Module):
        return
    for m in module.modules():
        if isinstance(m, StageBatchNorm2d):
            m.stage = stage
