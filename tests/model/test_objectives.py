"""The training objectives: each falls when overfitting one batch, and each extension changes
what it says it changes and nothing else."""

from __future__ import annotations

import pytest
import torch

from model.losses import travel_loss
from model.networks import LeadModels, start_generator
from model.objectives import (
    crop_partial_input,
    discriminator_losses,
    generator_losses,
    teacher_losses,
)
from model.pose import pose_matrices
from model.ppg import crop, stage_boxes
from tests.model.helpers import micro_config, one_batch


def _falls(losses: list[float]) -> bool:
    return sum(losses[-3:]) / 3 < 0.8 * sum(losses[:3]) / 3


def _ext(**groups: dict) -> dict:
    """micro_config's `extensions` override, e.g. _ext(loss={"w_travel": 0.5})."""
    return {"extensions": groups}


def test_teacher_loss_falls_when_overfitting_one_batch():
    torch.manual_seed(0)
    torch.set_flush_denormal(True)
    cfg = micro_config()
    models, batch = LeadModels(cfg), one_batch(cfg)
    opt = torch.optim.Adam([*models.teacher.parameters(), *models.pose.parameters()], lr=2e-3)
    losses = []
    for _ in range(25):
        loss, logs = teacher_losses(models, batch, cfg)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(logs["loss"])
    assert _falls(losses), losses


def test_travel_loss_holds_the_pose_translation_to_the_metres_driven():
    cfg0 = micro_config()
    cfg = micro_config(**_ext(loss={"w_travel": 0.5}))
    torch.manual_seed(0)
    models, batch = LeadModels(cfg), one_batch(cfg)
    torch.manual_seed(1)
    base, logs0 = teacher_losses(models, batch, cfg0)
    torch.manual_seed(1)
    total, logs = teacher_losses(models, batch, cfg)
    assert "travel" not in logs0
    assert float((total - base).detach()) == pytest.approx(0.5 * logs["travel"], rel=1e-5)
    # The synthetic camera steps 0.6 m a frame: the pose network, trained on the travel term
    # alone, learns that scale.
    opt = torch.optim.Adam(models.pose.parameters(), lr=1e-2)
    for _ in range(60):
        _, t_p = models.pose(batch.frames[:, 0], batch.frames[:, 1])
        _, t_n = models.pose(batch.frames[:, 1], batch.frames[:, 2])
        loss = travel_loss([t_p, t_n], batch.travel)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        _, t_n = models.pose(batch.frames[:, 1], batch.frames[:, 2])
    assert torch.allclose(t_n.norm(dim=1), torch.full((2,), 0.6), atol=0.05), t_n.norm(dim=1)


def test_automask_only_lowers_the_photometric_term():
    torch.manual_seed(0)
    cfg = micro_config()
    models, batch = LeadModels(cfg), one_batch(cfg)
    with torch.no_grad():
        torch.manual_seed(1)  # the same random input crop (part_input_keep) in both calls
        _, masked = teacher_losses(models, batch, cfg, automask=True)
        torch.manual_seed(1)
        _, plain = teacher_losses(models, batch, cfg, automask=False)
    assert masked["photo"] <= plain["photo"] + 1e-4
    assert masked["partial"] == pytest.approx(plain["partial"])


def test_crop_partial_input_keeps_one_box_inside_the_measured_extent():
    partial = torch.zeros(3, 1, 12, 14)
    partial[:, :, 2:10, 3:11] = 7.0  # an 8 x 8 extent
    partial[2] = 0.0  # an image without measurements stays empty
    torch.manual_seed(1)
    out = crop_partial_input(partial, (0.5, 1.0))
    for k in range(2):
        on = torch.nonzero(out[k, 0])
        (y0, x0), (y1, x1) = on.min(0).values.tolist(), on.max(0).values.tolist()
        assert y0 >= 2 and x0 >= 3 and y1 <= 9 and x1 <= 10  # inside the extent
        assert 4 <= y1 - y0 + 1 <= 8 and 4 <= x1 - x0 + 1 <= 8  # half to all of each side
        assert len(on) == (y1 - y0 + 1) * (x1 - x0 + 1)  # one solid box
        assert (out[k][out[k] > 0] == 7.0).all()  # values kept, none invented
    assert not out[2].any()
    full = crop_partial_input(partial, (1.0, 1.0))
    assert torch.equal(full, partial)


def test_generator_loss_falls_when_overfitting_one_batch():
    torch.manual_seed(0)
    torch.set_flush_denormal(True)
    cfg = micro_config(model={"dropout": 0.05})
    models, batch = LeadModels(cfg), one_batch(cfg)
    models.teacher.eval()
    models.pose.eval()
    start_generator(models)
    # 1e-3: at 2e-3 Adam overshoots the log-depth pseudo loss after ~10 steps on one batch.
    g_opt = torch.optim.Adam(models.generator.parameters(), lr=1e-3)
    d_opt = torch.optim.Adam(models.discs.parameters(), lr=1e-4)
    losses = []
    for _ in range(20):
        loss, logs, pairs = generator_losses(models, batch, cfg)
        g_opt.zero_grad()
        loss.backward()
        g_opt.step()
        d_loss = discriminator_losses(models, pairs, cfg)
        d_opt.zero_grad()
        d_loss.backward()
        d_opt.step()
        losses.append(logs["photo"] + logs["pseudo"])
    assert _falls(losses), losses


def test_generator_input_crop_changes_the_propagation_not_the_pseudo_target():
    torch.manual_seed(0)
    plain_cfg = micro_config(model={"dropout": 0.0}, **_ext(loss={"gen_part_input_keep": None}))
    crop_cfg = micro_config(
        model={"dropout": 0.0}, **_ext(loss={"gen_part_input_keep": (0.3, 0.3)})
    )
    same_cfg = micro_config(
        model={"dropout": 0.0}, **_ext(loss={"gen_part_input_keep": (1.0, 1.0)})
    )
    models, batch = LeadModels(plain_cfg), one_batch(plain_cfg)
    models.eval()
    with torch.no_grad():
        _, plain, pairs = generator_losses(models, batch, plain_cfg)
        _, same, _ = generator_losses(models, batch, same_cfg)  # the whole input kept
        _, cropped, crop_pairs = generator_losses(models, batch, crop_cfg)
    for k in ("photo", "pseudo", "scale"):  # "adv": the discriminator's random augmentation
        assert same[k] == pytest.approx(plain[k], rel=1e-4), k
    assert cropped["scale"] == pytest.approx(plain["scale"])  # s from the whole partial depth
    # Stage 1's real sample is the partial depth in box 0, now the cropped input's smaller box.
    assert crop_pairs[0][1].shape[-1] < pairs[0][1].shape[-1]
    assert cropped["pseudo"] != pytest.approx(plain["pseudo"])


def test_generator_stages_pass_on_the_measured_depth_with_keep_measured():
    torch.manual_seed(0)
    cfgs = {
        keep: micro_config(
            model={"dropout": 0.0},
            **_ext(model={"keep_measured": keep}, loss={"gen_part_input_keep": None}),
        )
        for keep in (False, True)
    }
    models, batch = LeadModels(cfgs[True]), one_batch(cfgs[True])
    models.eval()
    boxes = stage_boxes(batch.partial > 0, cfgs[True].model.n_stages)
    real = {}
    with torch.no_grad():
        for keep, cfg in cfgs.items():
            _, _, pairs = generator_losses(models, batch, cfg)
            # pairs[1][1]: the depth stage 1 passed on to stage 2 (the discriminator's real).
            real[keep] = (pairs[1][1], crop(batch.partial, boxes[1]))
    kept, part = real[True]
    on = part > 0
    assert on.any() and torch.equal(kept[on], part[on])
    free, _ = real[False]
    assert not torch.allclose(free[on], part[on], rtol=1e-3)
    assert torch.equal(kept[~on], free[~on])  # only the measured pixels change


def test_generator_partial_loss_scores_the_measurements_hidden_from_its_input():
    torch.manual_seed(0)
    off = micro_config(
        model={"dropout": 0.0}, **_ext(loss={"gen_part_input_keep": (0.3, 0.3), "w_gen_part": 0.0})
    )
    on = micro_config(
        model={"dropout": 0.0}, **_ext(loss={"gen_part_input_keep": (0.3, 0.3), "w_gen_part": 2.0})
    )
    models, batch = LeadModels(off), one_batch(off)
    models.eval()
    torch.manual_seed(1)
    base, logs_off, _ = generator_losses(models, batch, off)
    torch.manual_seed(1)  # the same input crop and discriminator augmentation
    total, logs_on, _ = generator_losses(models, batch, on)
    assert "partial" not in logs_off and logs_on["partial"] > 0
    assert total.item() == pytest.approx(base.item() + 2.0 * logs_on["partial"], rel=1e-4)
    models.generator.zero_grad()
    total.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in models.generator.parameters())


def test_generator_photometric_pose_is_scaled_by_s(monkeypatch):
    seen = []

    def spy(poses, translation_scale=1.0):
        seen.append(translation_scale)
        return pose_matrices(poses, translation_scale)

    monkeypatch.setattr("model.objectives.pose_matrices", spy)
    cfg = micro_config(model={"dropout": 0.0})
    models, batch = LeadModels(cfg), one_batch(cfg)
    models.eval()
    # A teacher of another scale than the returns, so that s is not 1.
    batch.partial.mul_(3.0)
    with torch.no_grad():
        logs = generator_losses(models, batch, cfg)[1]
    (scaled,) = seen
    assert isinstance(scaled, torch.Tensor) and scaled.shape == (batch.partial.shape[0],)
    assert torch.all((scaled - 1).abs() > 0.1)
    assert scaled.mean().item() == pytest.approx(logs["scale"], rel=1e-5)
