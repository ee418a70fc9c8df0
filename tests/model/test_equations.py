"""Every equation of the paper's method on small hand-made tensors: Eq. (1) median-ratio mixing,
the pseudo-depth scale s, Eq. (2) uncertainty, Eq. (3) the discriminator augmentation, Eq. (4)
PDC, the stage crops, and the STN propagation they make up."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from model.pdc import pdc_select, uncertainty
from model.ppg import (
    crop,
    discriminator_augment,
    keep_measured,
    masked_median,
    median_ratio_mix,
    pad_into,
    propagate,
    relative_boxes,
    stage_boxes,
    teacher_scale,
)
from model.stn import DepthNet


def _t(rows) -> torch.Tensor:
    return torch.tensor(rows, dtype=torch.float32)[None, None]


PREV = _t([[0, 0, 0, 0], [0, 10, 20, 30], [0, 0, 0, 0]])
BLUR = _t([[4, 4, 4, 4], [4, 5, 10, 15], [4, 4, 4, 4]])


def test_eq1_mixing_overlap_median():
    # median(D_{i-1} > 0) = 20; the teacher's median over the same pixels = 10: ratio 2.
    scaled, mixed = median_ratio_mix(PREV, BLUR, "overlap")
    assert torch.equal(scaled, 2 * BLUR)
    assert torch.equal(mixed, _t([[8, 8, 8, 8], [8, 10, 20, 30], [8, 8, 8, 8]]))


def test_eq1_mixing_literal_crop_median():
    # Literal reading: the teacher's median over its whole crop, {4 x 9, 5, 10, 15} -> 4: ratio 5.
    scaled, mixed = median_ratio_mix(PREV, BLUR, "crop")
    assert torch.equal(scaled, 5 * BLUR)
    assert torch.equal(mixed, _t([[20, 20, 20, 20], [20, 10, 20, 30], [20, 20, 20, 20]]))


def test_eq1_measured_median_ignores_a_biased_previous_stage():
    # D_{i-1} (a generator's output) is 10 % low on the measured pixel and elsewhere; the
    # "measured" support scales the teacher by the return alone: 22 / 11 = 2, not 19.8 / 10.
    measured = _t([[0, 0, 0, 0], [0, 0, 22, 0], [0, 0, 0, 0]])
    blur = _t([[4, 4, 4, 4], [4, 5, 11, 15], [4, 4, 4, 4]])
    scaled, mixed = median_ratio_mix(0.9 * 2 * blur * (PREV > 0), blur, "measured", measured)
    assert torch.allclose(scaled, 2 * blur)
    assert torch.allclose(mixed[PREV == 0], 2 * blur[PREV == 0])
    assert torch.allclose(mixed[PREV > 0], 1.8 * blur[PREV > 0])  # D_{i-1} itself is kept
    with pytest.raises(ValueError, match="needs the measured depth"):
        median_ratio_mix(PREV, BLUR, "measured")
    # Without a return in the crop the ratio is 1.
    scaled, _ = median_ratio_mix(PREV, BLUR, "measured", torch.zeros_like(BLUR))
    assert torch.equal(scaled, BLUR)


def test_eq1_without_previous_depth_keeps_the_teacher():
    scaled, mixed = median_ratio_mix(torch.zeros_like(BLUR), BLUR)
    assert torch.equal(scaled, BLUR) and torch.equal(mixed, BLUR)


def test_eq1_rejects_unknown_support():
    with pytest.raises(ValueError, match="median support"):
        median_ratio_mix(PREV, BLUR, "everything")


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


SAMPLES = torch.tensor(
    [[9.0, 11.0, 11.0, 1.0], [12.0, 12.0, 14.0, 2.0], [10.5, 13.0, 12.5, 6.0]]
).view(3, 1, 1, 1, 4)


def test_eq4_pdc_per_pixel_choice():
    previous = _t([[10, 10, 0, 0]])
    partial = _t([[0, 12, 12, 0]])
    out = pdc_select(SAMPLES, previous, partial, lam=2.0)
    # px0: |d - 10| -> 1, 2, 0.5 -> 10.5.  px1: |d - 10| + 2|d - 12| -> 3, 2, 5 -> 12.
    # px2: 2|d - 12| -> 2, 4, 1 -> 12.5.   px3: unconstrained, all tie -> the mean of 1, 2, 6.
    assert out.flatten().tolist() == [10.5, 12.0, 12.5, 3.0]


def test_eq4_lambda_trades_previous_stage_against_partial_depth():
    previous, partial = _t([[10.0]]), _t([[13.0]])
    samples = torch.tensor([10.2, 12.9]).view(2, 1, 1, 1, 1)
    assert float(pdc_select(samples, previous, partial, lam=0.1)) == pytest.approx(10.2)
    assert float(pdc_select(samples, previous, partial, lam=10.0)) == pytest.approx(12.9)


def test_eq2_uncertainty_is_population_std():
    u = uncertainty(SAMPLES).flatten()
    assert u[3].item() == pytest.approx(math.sqrt(((1 - 3) ** 2 + (2 - 3) ** 2 + (6 - 3) ** 2) / 3))
    assert u[0].item() == pytest.approx(float(torch.tensor([9.0, 12.0, 10.5]).std(correction=0)))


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


def test_measured_support_keeps_a_biased_stage_out_of_the_next_ring():
    # The teacher is a third of the truth and the returns are the truth, so s = 3. A generator
    # 10 % short: "overlap" carries its bias into stage 2's ring through Eq. (1)'s ratio (0.81
    # of the truth after stage 2's own 0.9), "measured" scales by the returns (0.9 of it).
    truth = 5.0 + torch.rand(1, 1, 64, 96) * 50
    partial = torch.zeros_like(truth)
    partial[..., 24:40:2, 36:60:3] = truth[..., 24:40:2, 36:60:3]
    rgb = torch.rand(1, 3, 64, 96)
    runs = {
        sup: propagate(
            _biased,
            rgb,
            partial,
            truth / 3,
            n_stages=3,
            n_samples=2,
            composition="mean",
            mix_support=sup,
        )
        for sup in ("overlap", "measured")
    }
    # Stage 1 mixes with D_0, the partial depth itself: the same for both supports.
    assert torch.equal(runs["overlap"].stages[0], runs["measured"].stages[0])
    ring = _new_ring(runs["measured"], 2)
    want = crop(truth, runs["measured"].boxes[2])[ring]
    assert torch.allclose(runs["measured"].stages[1][ring], 0.9 * want, rtol=1e-5)
    assert torch.allclose(runs["overlap"].stages[1][ring], 0.81 * want, rtol=1e-5)
    # Eq. (1) alone ("stn") rescales a wrong teacher exactly with either support.
    stn = propagate(None, rgb, partial, truth / 3, composition="stn", mix_support="measured")
    assert torch.allclose(stn.depth, truth, rtol=1e-5)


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
