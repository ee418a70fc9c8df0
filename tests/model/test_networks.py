"""The networks a config builds, and the generator's start from the teacher's weights (§3.2),
full-resolution skip and per-stage statistics included."""

from __future__ import annotations

import torch
from torch import nn

from model.networks import LeadModels, start_generator
from model.objectives import generator_losses
from model.stagenorm import StageBatchNorm2d
from tests.model.helpers import micro_config, one_batch


def test_the_config_builds_one_discriminator_per_stage_and_stage_norm_on_request():
    plain = LeadModels(micro_config())
    staged = LeadModels(micro_config(extensions={"model": {"stage_norm": True}}))
    assert len(plain.discs) == micro_config().model.n_stages
    assert not any(isinstance(m, StageBatchNorm2d) for m in plain.generator.modules())
    assert any(isinstance(m, StageBatchNorm2d) for m in staged.generator.modules())
    assert not any(isinstance(m, StageBatchNorm2d) for m in staged.teacher.modules())


def test_generator_with_the_full_res_skip_starts_as_the_teacher_and_trains_the_skip():
    torch.manual_seed(0)
    cfg = micro_config(
        model={"dropout": 0.0}, extensions={"model": {"generator_full_res_skip": True}}
    )
    models, batch = LeadModels(cfg), one_batch(cfg)
    models.eval()
    rgb, part = batch.frames[:, 1], batch.partial
    with torch.no_grad():
        teacher = models.teacher(rgb, part)[0]
        assert not torch.allclose(models.generator(rgb, part)[0], teacher)
        start_generator(models)
        assert torch.allclose(models.generator(rgb, part)[0], teacher, rtol=1e-6, atol=0)
    w = models.generator.decoder.up1[-1].conv.weight
    n = models.teacher.decoder.up1[-1].conv.weight.shape[1]
    assert w.shape[1] == n + 2 * cfg.model.stem_channels and not w[:, n:].any()
    loss, _, _ = generator_losses(models, batch, cfg)
    loss.backward()
    assert w.grad[:, n:].abs().sum() > 0  # the zero weights are trained from the first step


def test_the_generator_starts_with_the_teachers_statistics_at_every_stage():
    torch.manual_seed(0)
    cfg = micro_config(extensions={"model": {"stage_norm": True}})
    models = LeadModels(cfg)
    with torch.no_grad():
        for m in models.teacher.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.running_mean.uniform_(-1, 1)
    start_generator(models)
    pairs = [
        (g, t)
        for g, t in zip(models.generator.modules(), models.teacher.modules())
        if isinstance(g, StageBatchNorm2d)
    ]
    assert pairs
    for g, t in pairs:
        assert torch.equal(g.running_mean, t.running_mean)
        assert torch.equal(g.stage_mean, t.running_mean.expand_as(g.stage_mean))
