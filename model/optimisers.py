"""The optimisers of the three trained parts, the step-decay learning rate, and one optimiser
step (backward, gradient averaging over processes, update)."""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from model.config import TrainConfig
from model.distributed import average_gradients
from model.networks import LeadModels


class Optimisers:
    """Adam for teacher + pose, for the generator, and for the discriminators, with one GradScaler
    each (active only for fp16 autocast)."""

    def __init__(self, models: LeadModels, cfg: TrainConfig, device: torch.device) -> None:
        o = cfg.optim
        self.teacher = torch.optim.Adam(
            [*models.teacher.parameters(), *models.pose.parameters()], lr=o.lr
        )
        self.generator = torch.optim.Adam(models.generator.parameters(), lr=o.lr)
        self.disc = torch.optim.Adam(models.discs.parameters(), lr=o.disc_lr, betas=(0.5, 0.999))
        fp16 = device.type == "cuda" and cfg.amp and not torch.cuda.is_bf16_supported()
        self.scalers = {
            k: torch.amp.GradScaler("cuda", enabled=fp16) for k in ("teacher", "generator", "disc")
        }

    def state_dict(self) -> dict[str, Any]:
        return {
            "teacher": self.teacher.state_dict(),
            "generator": self.generator.state_dict(),
            "disc": self.disc.state_dict(),
            "scalers": {k: v.state_dict() for k, v in self.scalers.items()},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.teacher.load_state_dict(state["teacher"])
        self.generator.load_state_dict(state["generator"])
        self.disc.load_state_dict(state["disc"])
        for k, v in self.scalers.items():
            v.load_state_dict(state["scalers"][k])


def set_lr(
    opt: torch.optim.Optimizer, base: float, phase_step: int, phase_steps: int, cfg: TrainConfig
) -> None:
    """Step decay at `lr_decay_at` of the phase (Monodepth2's StepLR at epoch 15 of 20), computed
    from the step so it needs no scheduler state and steps after the optimiser as it should."""
    decayed = phase_step >= math.ceil(cfg.optim.lr_decay_at * phase_steps)
    for g in opt.param_groups:
        g["lr"] = base * (cfg.optim.lr_decay if decayed else 1.0)


def optimiser_step(
    loss: torch.Tensor,
    opt: torch.optim.Optimizer,
    scaler: torch.amp.GradScaler,
    module: nn.Module,
    world: int,
) -> None:
    """Back-propagate `loss`, average `module`'s gradients over the processes, update `opt`."""
    opt.zero_grad(set_to_none=True)
    scaler.scale(loss).backward()
    average_gradients(module, world)
    scaler.step(opt)
    scaler.update()
