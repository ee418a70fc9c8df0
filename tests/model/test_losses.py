"""The training losses on hand-computed cases."""

from __future__ import annotations

import math

import pytest
import torch

from model.losses import (
    appearance_error,
    discriminator_loss,
    generator_adversarial_loss,
    min_reprojection,
    partial_depth_loss,
    pseudo_depth_loss,
    smoothness,
    ssim_distance,
    travel_loss,
)


def _const(v: float, shape=(1, 3, 6, 6)) -> torch.Tensor:
    # float64: SSIM's variance (E[x^2] - E[x]^2) cancels badly in float32 on constant windows.
    return torch.full(shape, v, dtype=torch.float64)


def test_ssim_of_identical_images_is_zero():
    x = torch.rand(2, 3, 8, 9)
    assert float(ssim_distance(x, x).max()) < 1e-6


def test_ssim_of_two_constants_by_hand():
    # Constant windows: SSIM = (2ab + C1) / (a^2 + b^2 + C1); distance = (1 - SSIM) / 2.
    a, b, c1 = 0.2, 0.6, 0.01**2
    expected = (1 - (2 * a * b + c1) / (a * a + b * b + c1)) / 2
    assert float(ssim_distance(_const(a), _const(b)).mean()) == pytest.approx(expected, rel=1e-5)


def test_appearance_error_weights_ssim_and_l1():
    a, b, c1 = 0.2, 0.6, 0.01**2
    ssim = (1 - (2 * a * b + c1) / (a * a + b * b + c1)) / 2
    err = appearance_error(_const(a), _const(b), 0.85)
    assert err.shape == (1, 1, 6, 6)
    assert float(err.mean()) == pytest.approx(0.85 * ssim + 0.15 * 0.4, rel=1e-5)


def test_min_reprojection_takes_the_per_pixel_minimum():
    target = _const(0.5)
    near = _const(0.6)  # L1 0.1
    far = _const(0.2)  # L1 0.3
    near[..., :3] = 0.2  # the left half is better matched by ...
    far[..., :3] = 0.5  # ... the other source there
    loss, mask = min_reprojection(target, [near, far], None, ssim_weight=0.0)
    assert float(loss) == pytest.approx(0.05)  # 0 on the left, 0.1 on the right
    assert bool(mask.all())


def test_automask_drops_pixels_where_an_unwarped_source_matches_better():
    target = _const(0.5)
    warped = [_const(0.7), _const(0.7)]
    sources = [_const(0.5), _const(0.9)]  # source t-1 equals the target: static scene
    loss, mask = min_reprojection(target, warped, sources, ssim_weight=0.0)
    assert not bool(mask.any())
    assert float(loss) == pytest.approx(0.0, abs=1e-4)


def test_partial_depth_loss_by_hand():
    depth = torch.tensor([10.0, 20.0, 5.0]).view(1, 1, 1, 3)
    partial = torch.tensor([12.0, 0.0, 4.0]).view(1, 1, 1, 3)
    # L1 over measured pixels (2 + 1) / 2 = 1.5, divided by the mean measured depth 8.
    assert float(partial_depth_loss(depth, partial)) == pytest.approx(1.5 / 8)
    assert float(partial_depth_loss(depth, torch.zeros_like(partial))) == 0.0


def test_smoothness_zero_for_constant_depth_and_edge_aware():
    img = torch.zeros(1, 3, 4, 6)
    assert float(smoothness(torch.full((1, 1, 4, 6), 7.0), img)) == 0.0
    depth = torch.ones(1, 1, 4, 6)
    depth[..., 3:] = 2.0
    edge = img.clone()
    edge[..., 3:] = 1.0  # an image edge where the depth steps
    assert float(smoothness(depth, edge)) < float(smoothness(depth, img))


def test_pseudo_depth_loss_ignores_a_common_scale_and_is_zero_on_equal_maps():
    torch.manual_seed(0)
    pred, pseudo = 5 + torch.rand(1, 1, 8, 8) * 20, 5 + torch.rand(1, 1, 8, 8) * 20
    kw = {"min_depth": 1.0, "max_depth": 1000.0}
    a = pseudo_depth_loss(pred, pseudo, 0.95, **kw)
    assert float(pseudo_depth_loss(3 * pred, 3 * pseudo, 0.95, **kw)) == pytest.approx(
        float(a), rel=1e-5
    )
    assert float(pseudo_depth_loss(pseudo, pseudo, 0.95, **kw)) < 1e-6


def test_pseudo_depth_loss_weighs_near_and_far_structure_alike():
    # A street: a near half at 10 m and a far half at 300 m; the same +-20 % texture put on
    # either half costs the same, where max-normalised depth would hide the near one.
    pseudo = torch.cat([torch.full((1, 1, 8, 8), 10.0), torch.full((1, 1, 8, 8), 300.0)], dim=3)
    tex = 1 + 0.2 * torch.sign(torch.randn(1, 1, 8, 8, generator=torch.Generator().manual_seed(0)))
    near, far = pseudo.clone(), pseudo.clone()
    near[..., :8] *= tex
    far[..., 8:] *= tex
    kw = {"min_depth": 1.0, "max_depth": 1000.0}
    a, b = (float(pseudo_depth_loss(x, pseudo, 0.95, **kw)) for x in (near, far))
    assert a > 1e-3 and a == pytest.approx(b, rel=0.05)


def test_gan_losses_at_zero_logits():
    z = torch.zeros(4)
    assert float(discriminator_loss(z, z)) == pytest.approx(2 * math.log(2))
    assert float(generator_adversarial_loss(z)) == pytest.approx(math.log(2))
    assert float(discriminator_loss(torch.full((4,), 10.0), torch.full((4,), -10.0))) < 1e-3


def test_travel_loss_by_hand_skips_unknown_distances():
    t_prev = torch.tensor([[3.0, 0.0, 4.0], [0.0, 0.0, 1.0]])  # |t| = 5 and 1 m
    t_next = torch.tensor([[0.0, 0.6, 0.8], [0.0, 0.0, 2.0]])  # |t| = 1 and 2 m
    travel = torch.tensor([[4.0, float("nan")], [1.5, 2.0]])
    # known pairs: |5 - 4| = 1, |1 - 1.5| = 0.5, |2 - 2| = 0
    assert float(travel_loss([t_prev, t_next], travel)) == pytest.approx(0.5)
    none = torch.full((2, 2), float("nan"))
    assert float(travel_loss([t_prev, t_next], none)) == 0.0
    t = t_prev.clone().requires_grad_(True)
    travel_loss([t, t_next], torch.tensor([[4.0, float("nan")], [float("nan")] * 2])).backward()
    assert torch.allclose(t.grad[0], torch.tensor([0.6, 0.0, 0.8])) and not t.grad[1].any()
