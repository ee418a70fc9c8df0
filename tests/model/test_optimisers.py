"""The learning-rate schedule and one optimiser step."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from model.networks import LeadModels
from model.optimisers import Optimisers, optimiser_step, set_lr
from tests.model.helpers import micro_config


def test_the_learning_rate_steps_down_at_its_fraction_of_the_phase():
    cfg = micro_config(optim={"lr_decay_at": 0.75, "lr_decay": 0.1})
    opts = Optimisers(LeadModels(cfg), cfg, torch.device("cpu"))
    rates = []
    for step in range(8):
        set_lr(opts.generator, 2e-3, step, 8, cfg)
        rates.append(opts.generator.param_groups[0]["lr"])
    assert rates == pytest.approx([2e-3] * 6 + [2e-4] * 2)


def test_an_optimiser_step_moves_the_weights_against_the_gradient():
    torch.manual_seed(0)
    net = nn.Linear(3, 1, bias=False)
    opt = torch.optim.SGD(net.parameters(), lr=0.5)
    scaler = torch.amp.GradScaler("cuda", enabled=False)
    before = net.weight.detach().clone()
    x = torch.ones(1, 3)
    optimiser_step(net(x).sum(), opt, scaler, net, world=1)
    assert torch.allclose(net.weight, before - 0.5 * x)
