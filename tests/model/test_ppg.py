"""The PPG equations on small hand-made tensors: Eq. (1) median-ratio mixing, the pseudo-depth
scale s, Eq. (3) the discriminator augmentation, the stage crops, one stage of the propagation,
and the propagation they make up."""

from __future__ import annotations

import itertools

import pytest
import torch

from model.ppg import (
    Discriminator,
    compose,
    crop,
    discriminator_augment,
    generate,
    keep_measured,
    masked_median,
    median_ratio_mix,
    pad_into,
    propagate,
    relative_boxes,
    stage_boxes,
    stage_input,
    teacher_scale,
)
from model.stn import DepthNet


def _t(rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float32)[None, None]


PREV = _t([[0, 0, 0, 0], [0, 10, 20, 30], [0, 0, 0, 0]])
BLUR = _t([[4, 4, 4, 4], [4, 5, 10, 15], [4, 4, 4, 4]])


def test_eq1_mixing_overlap_median():
    # median(D_{i-1} > 0) = 20; the teacher's median over the same pixels = 10: ratio 2.
    scaled, mixed = median_ratio_mix(PREV, BLUR)
    assert torch.equal(scaled, 2 * BLUR)
    assert torch.equal(mixed, _t([[8, 8, 8, 8], [8, 10, 20, 30], [8, 8, 8, 8]]))


def test_eq1_without_previous_depth_keeps_the_teacher():
    scaled, mixed = median_ratio_mix(torch.zeros_like(BLUR), BLUR)
    assert torch.equal(scaled, BLUR) and torch.equal(mixed, BLUR)


def test_masked_median_averages_the_middle_pair_per_image():
    x = torch.tensor([[1.0, 2.0, 3.0, 10.0], [5.0, 7.0, 100.0, 0.0]]).view(2, 1, 1, 4)
    mask = torch.tensor([[True, True, True, True], [True, True, False, False]]).view(2, 1, 1, 4)
    assert masked_median(x, mask).tolist() == [2.5, 6.0]


def test_pseudo_depth_scale_s():
    # s = median(D_part > 0) / median(D_t sgn(D_part)) = median{6, 12, 9} / median{2, 4, 3} = 3.
    partial = _t([[0, 6, 0, 12, 9]])
    teacher = _t([[1, 2, 3, 4, 3]])
    assert teacher_scale(teacher, partial).tolist() == [3.0]
    assert teacher_scale(teacher, torch.zeros_like(partial)).tolist() == [1.0]


def test_stage_boxes_grow_linearly_from_partial_box_to_image():
    valid = torch.zeros(1, 1, 40, 100, dtype=torch.bool)
    valid[..., 15:25, 40:60] = True
    boxes = stage_boxes(valid, 5, min_size=8)
    got = [b[0].tolist() for b in boxes]
    assert got == [
        [15, 40, 10, 20],
        [12, 32, 16, 36],
        [9, 24, 22, 52],
        [6, 16, 28, 68],
        [3, 8, 34, 84],
        [0, 0, 40, 100],
    ]


def test_stage_boxes_nest_and_hold_the_partial_depth_near_a_border():
    valid = torch.zeros(2, 1, 64, 96, dtype=torch.bool)
    valid[0, :, 50:64, 30:60] = True  # bottom crop
    valid[1, :, 2:9, 80:95] = True  # top-right corner
    boxes = stage_boxes(valid, 5)
    for a, b in itertools.pairwise(boxes):
        for k in range(2):
            ya, xa, ha, wa = a[k].tolist()
            yb, xb, hb, wb = b[k].tolist()
            assert yb <= ya and xb <= xa and ya + ha <= yb + hb and xa + wa <= xb + wb
            assert yb >= 0 and xb >= 0 and yb + hb <= 64 and xb + wb <= 96
    assert boxes[0][0].tolist()[0] <= 50 and sum(boxes[0][0].tolist()[::2]) >= 64
    assert boxes[-1].tolist() == [[0, 0, 64, 96]] * 2
    assert all(int(b[0, 2]) >= 64 for b in boxes[1:])  # the U-Net's minimum crop


def test_crop_and_pad_place_the_previous_stage_in_the_next():
    x = torch.arange(2 * 1 * 6 * 8, dtype=torch.float32).view(2, 1, 6, 8)
    inner = torch.tensor([[1, 2, 2, 3], [3, 4, 2, 3]])
    outer = torch.tensor([[0, 1, 4, 5], [2, 3, 4, 5]])
    padded = pad_into(crop(x, inner), inner, outer)
    expected = crop(x, outer)
    mask = torch.zeros_like(expected)
    for k, (y, x0, h, w) in enumerate(relative_boxes(inner, outer).tolist()):
        mask[k, :, y : y + h, x0 : x0 + w] = 1
    assert torch.equal(padded, expected * mask)


def test_eq3_discriminator_augmentation_ranges():
    torch.manual_seed(0)
    depth = torch.full((16, 1, 20, 30), 10.0)
    for _ in range(10):
        rgb, d = discriminator_augment(torch.rand(16, 3, 20, 30), depth)
        s = d.flatten(1)[:, 0] / 10.0
        assert torch.all((s >= 0.8) & (s <= 1.2)) and len(set(s.tolist())) > 1  # one S per image
        assert rgb.shape[-2:] == d.shape[-2:]
        assert 10 <= d.shape[-2] <= 36 and 15 <= d.shape[-1] <= 54


@pytest.mark.parametrize("size", [(8, 8), (20, 33), (64, 96)])
def test_discriminator_any_size(size):
    disc = Discriminator(width=4)
    assert disc(torch.rand(2, 3, *size), torch.rand(2, 1, *size) * 50).shape == (2,)


def test_stn_propagation_rescales_a_teacher_with_the_right_relative_depth_exactly():
    # A teacher off by a factor 2 everywhere: Eq. (1) at every stage recovers the metric depth.
    truth = 5.0 + torch.rand(1, 1, 64, 96) * 50
    partial = torch.zeros_like(truth)
    partial[..., 24:40, 36:60] = truth[..., 24:40, 36:60]
    p = propagate(None, torch.rand(1, 3, 64, 96), partial, truth / 2, composition="stn")
    assert torch.allclose(p.depth, truth, rtol=1e-5)
    assert p.uncertainty is None and len(p.stages) == 5


def _biased(rgb, depth, returns=None):
    """A stand-in generator that returns its input 10 % short."""
    return (0.9 * depth,)


def _new_ring(p, i: int) -> torch.Tensor:
    """Stage i's pixels (in its crop) that no earlier stage covered."""
    inner = relative_boxes(p.boxes[i - 1], p.boxes[i])[0]
    ring = torch.ones_like(p.stages[i - 1], dtype=torch.bool)
    y, x, h, w = (int(v) for v in inner)
    ring[..., y : y + h, x : x + w] = False
    return ring


def test_overlap_median_carries_a_biased_stage_into_the_next_ring():
    # The teacher is a third of the truth and the returns are the truth, so s = 3. A generator
    # 10 % short carries its bias into stage 2's ring through Eq. (1)'s ratio (0.81 of the
    # truth after stage 2's own 0.9): each stage scales the teacher by its input, not by the
    # returns.
    truth = 5.0 + torch.rand(1, 1, 64, 96) * 50
    partial = torch.zeros_like(truth)
    partial[..., 24:40:2, 36:60:3] = truth[..., 24:40:2, 36:60:3]
    rgb = torch.rand(1, 3, 64, 96)
    run = propagate(_biased, rgb, partial, truth / 3, n_stages=3, n_samples=2, composition="mean")
    ring = _new_ring(run, 2)
    want = crop(truth, run.boxes[2])[ring]
    assert torch.allclose(run.stages[1][ring], 0.81 * want, rtol=1e-5)
    # Eq. (1) alone ("stn") rescales a wrong teacher exactly.
    stn = propagate(None, rgb, partial, truth / 3, composition="stn")
    assert torch.allclose(stn.depth, truth, rtol=1e-5)


def test_a_stage_pads_the_previous_depth_mixes_it_and_samples_the_generator():
    truth = 5.0 + torch.rand(2, 1, 64, 96) * 50
    partial = torch.zeros_like(truth)
    partial[..., 24:40:2, 36:60:3] = truth[..., 24:40:2, 36:60:3]
    rgb = torch.rand(2, 3, 64, 96)
    boxes = stage_boxes(partial > 0, 3)
    stage = stage_input(1, boxes, crop(partial, boxes[0]), rgb, partial, truth / 2)
    assert stage.index == 1 and torch.equal(stage.box, boxes[1])
    assert torch.equal(stage.rgb, crop(rgb, boxes[1]))
    assert torch.equal(stage.partial, crop(partial, boxes[1]))
    assert torch.equal(stage.previous, pad_into(crop(partial, boxes[0]), boxes[0], boxes[1]))
    scaled, mixed = median_ratio_mix(stage.previous, crop(truth / 2, boxes[1]))
    assert torch.equal(stage.scaled, scaled) and torch.equal(stage.mixed, mixed)
    seen = []

    def spy(rgb, depth, returns=None):
        seen.append(returns)
        return (depth * (1 + torch.arange(len(depth)).view(-1, 1, 1, 1)),)

    samples = generate(spy, stage, 3, return_mask=True)
    assert samples.shape == (3, 2, *stage.mixed.shape[1:])
    for k in range(3):  # sample k of every image is the k-th block of the batched call
        assert torch.equal(
            samples[k], stage.mixed * torch.arange(1 + 2 * k, 3 + 2 * k).view(-1, 1, 1, 1)
        )
    assert torch.equal(seen[0], stage.partial.repeat(3, 1, 1, 1))
    generate(spy, stage, 1)
    assert seen[1] is None
    assert torch.equal(compose(samples, stage, "mean", 1.0), samples.mean(dim=0))


def test_pdc_propagation_shapes_per_stage():
    torch.manual_seed(0)
    gen = DepthNet(
        width=8, stem_channels=4, decoder_channels=(4, 4, 8, 8, 16), max_depth=100.0, dropout=0.3
    ).eval()
    partial = torch.zeros(2, 1, 64, 96)
    partial[..., 24:40, 36:60] = 20.0
    teacher = torch.full((2, 1, 64, 96), 10.0)
    p = propagate(gen, torch.rand(2, 3, 64, 96), partial, teacher, n_stages=3, n_samples=4, lam=1.0)
    assert p.depth.shape == (2, 1, 64, 96) and p.uncertainty.shape == (2, 1, 64, 96)
    assert float(p.uncertainty.min()) >= 0 and float(p.uncertainty.max()) > 0
    for stage, box in zip(p.stages, p.boxes[1:]):
        assert stage.shape[-2:] == tuple(box[0, 2:].tolist())


def test_keep_measured_replaces_only_the_measured_pixels():
    depth = _t([[7, 7, 7], [7, 7, 7]])
    partial = _t([[0, 12.5, 0], [3, 0, 0]])
    assert torch.equal(keep_measured(depth, partial), _t([[7, 12.5, 7], [3, 7, 7]]))


@pytest.mark.parametrize("composition", ["mean", "pdc"])
def test_propagation_keeps_the_measurements_at_every_stage(composition):
    torch.manual_seed(0)
    gen = DepthNet(
        width=8, stem_channels=4, decoder_channels=(4, 4, 8, 8, 16), max_depth=100.0, dropout=0.3
    ).eval()
    partial = torch.zeros(1, 1, 64, 96)
    partial[..., 24:40:3, 36:60:2] = 20.0 + 30 * torch.rand(1, 1, 6, 12)
    args = (gen, torch.rand(1, 3, 64, 96), partial, torch.full((1, 1, 64, 96), 10.0))
    kept = propagate(*args, n_stages=3, n_samples=3, composition=composition, keep=True)
    torch.manual_seed(1)
    free = propagate(*args, n_stages=3, n_samples=3, composition=composition)
    on = partial > 0
    assert torch.equal(kept.depth[on], partial[on])
    assert not torch.allclose(free.depth[on], partial[on], rtol=1e-3)
    for stage, box in zip(kept.stages, kept.boxes[1:]):
        part_i = crop(partial, box)
        assert torch.equal(stage[part_i > 0], part_i[part_i > 0])
