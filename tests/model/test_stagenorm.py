"""Per-stage BatchNorm statistics of the generator (model.stagenorm,
`extensions.model.stage_norm`)."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from model.networks import LeadModels
from model.objectives import generator_losses
from model.ppg import propagate
from model.stagenorm import StageBatchNorm2d, copy_running_to_stages, set_stage, stage_norm
from tests.model.helpers import micro_config, one_batch


def _bn_net(seed: int = 0) -> nn.Sequential:
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Conv2d(2, 3, 3, padding=1), nn.BatchNorm2d(3), nn.ReLU())
    net.train()
    for _ in range(3):  # running statistics that are not the defaults
        net(torch.randn(4, 2, 6, 7) * 2 + 1)
    return net.eval()


def test_conversion_keeps_the_weights_and_outputs_at_every_stage():
    net = _bn_net()
    x = torch.randn(2, 2, 6, 7)
    with torch.no_grad():
        ref = net(x)
        stage_norm(net, 3)
        bn = net[1]
        assert isinstance(bn, StageBatchNorm2d) and bn.stage_mean.shape == (3, 3)
        for stage in (None, 0, 1, 2):
            set_stage(net, stage)
            assert torch.allclose(net(x), ref, atol=1e-6)


def test_a_training_forward_updates_only_its_stage_and_normalises_with_the_batch():
    net = stage_norm(_bn_net(), 3)
    bn = net[1]
    shared = bn.running_mean.clone()
    before = bn.stage_mean.clone()
    x = torch.randn(4, 3, 5, 5) * 3 + 2
    bn.train()
    set_stage(net, 1)
    y = bn(x)
    mean, var = x.mean(dim=(0, 2, 3)), x.var(dim=(0, 2, 3), unbiased=False)
    expect = (x - mean.view(1, -1, 1, 1)) / (var.view(1, -1, 1, 1) + bn.eps).sqrt()
    expect = expect * bn.weight.view(1, -1, 1, 1) + bn.bias.view(1, -1, 1, 1)
    assert torch.allclose(y, expect, atol=1e-5)
    m = bn.momentum
    assert torch.allclose(bn.stage_mean[1], (1 - m) * before[1] + m * mean, atol=1e-6)
    assert torch.equal(bn.stage_mean[0], before[0]) and torch.equal(bn.stage_mean[2], before[2])
    assert torch.equal(bn.running_mean, shared)  # the shared statistics are left alone
    assert bn.stage_batches.tolist() == [0, 1, 0]


def test_eval_normalises_each_stage_with_its_own_statistics():
    bn = StageBatchNorm2d(2, 2).eval()
    with torch.no_grad():
        bn.weight.copy_(torch.tensor([2.0, 1.0]))
        bn.bias.copy_(torch.tensor([0.5, -1.0]))
        bn.stage_mean.copy_(torch.tensor([[1.0, 2.0], [-3.0, 0.0]]))
        bn.stage_var.copy_(torch.tensor([[4.0, 1.0], [9.0, 16.0]]))
    x = torch.ones(1, 2, 1, 1)
    for stage in (0, 1):
        bn.stage = stage
        m, v = bn.stage_mean[stage], bn.stage_var[stage]
        expect = (1 - m) / (v + bn.eps).sqrt() * bn.weight + bn.bias
        assert torch.allclose(bn(x).flatten(), expect, atol=1e-6)
    bn.stage = None  # the shared statistics: mean 0, variance 1 by default
    assert torch.allclose(bn(x).flatten(), bn.weight / (1 + bn.eps) ** 0.5 + bn.bias)


def test_without_momentum_a_stage_keeps_the_cumulative_mean_of_its_batches():
    # momentum None: nn.BatchNorm2d's cumulative average, per stage.
    bn = StageBatchNorm2d(1, 2, momentum=None).train()
    bn.stage = 0
    batches = [
        torch.full((2, 1, 2, 2), v) + torch.tensor([0.0, 1.0]).view(2, 1, 1, 1) for v in (1, 5)
    ]
    for x in batches:
        bn(x)
    assert bn.stage_mean[0].item() == pytest.approx((1.5 + 5.5) / 2)
    # Unbiased variance of each batch (8 values: four 0s and four 1s around the mean) averaged.
    assert bn.stage_var[0].item() == pytest.approx(0.25 * 8 / 7)
    assert bn.stage_batches.tolist() == [2, 0]


def test_generator_losses_and_propagate_run_each_stage_at_its_own_statistics(monkeypatch):
    torch.manual_seed(0)
    cfg = micro_config(extensions={"model": {"stage_norm": True}})
    n = cfg.model.n_stages
    models, batch = LeadModels(cfg), one_batch(cfg)
    models.teacher.eval()
    models.pose.eval()
    models.generator.train()
    with torch.no_grad():
        generator_losses(models, batch, cfg)
    bn = next(m for m in models.generator.modules() if isinstance(m, StageBatchNorm2d))
    assert bn.stage_batches.tolist() == [1] * n  # one forward per stage, each at its own
    seen = []
    monkeypatch.setattr(
        "model.ppg.set_stage", lambda module, stage: (seen.append(stage), set_stage(module, stage))
    )
    models.eval()
    rgb, part = batch.frames[:, 1], batch.partial
    with torch.no_grad():
        out = propagate(models.generator, rgb, part, models.teacher(rgb, part)[0], n, 2)
        # Other statistics for the last stage change the output.
        for m in models.generator.modules():
            if isinstance(m, StageBatchNorm2d):
                m.stage_mean[n - 1] += 0.5
        torch.manual_seed(0)
        a = propagate(models.generator, rgb, part, models.teacher(rgb, part)[0], n, 2)
    assert seen[:n] == list(range(n))
    assert out.depth.shape == a.depth.shape and not torch.allclose(out.depth, a.depth)


def test_copy_running_to_stages_resets_the_counts():
    bn = StageBatchNorm2d(2, 3)
    bn.stage_batches.fill_(4)
    bn.running_mean.fill_(0.7)
    copy_running_to_stages(bn)
    assert bn.stage_batches.tolist() == [0, 0, 0]
    assert torch.allclose(bn.stage_mean, torch.full((3, 2), 0.7))


@pytest.mark.parametrize("flag", [True, False])
def test_return_mask_hands_each_generator_call_the_returns_of_its_input(monkeypatch, flag):
    """`extensions.model.generator_return_mask`: training passes the crop of the propagation's input (the
    partial depth, or its random crop) and `propagate` the stage's crop of the partial depth;
    without the option no mask is passed."""
    torch.manual_seed(0)
    cfg = micro_config(extensions={"model": {"generator_return_mask": flag}})
    models, batch = LeadModels(cfg), one_batch(cfg)
    seen = []
    forward = models.generator.forward

    def spy(rgb, depth, returns=None):
        seen.append(returns)
        if returns is not None:
            assert returns.shape == depth.shape and (returns > 0).any()
            assert ((returns > 0) <= (depth > 0)).all()  # the returns lie inside D_i^m
        return forward(rgb, depth, returns)

    monkeypatch.setattr(models.generator, "forward", spy)
    n = cfg.model.n_stages
    rgb, part = batch.frames[:, 1], batch.partial
    with torch.no_grad():
        generator_losses(models, batch, cfg)
        propagate(models.generator, rgb, part, models.teacher(rgb, part)[0], n, 2, return_mask=flag)
    assert len(seen) == 2 * n
    assert all((r is not None) == flag for r in seen)
