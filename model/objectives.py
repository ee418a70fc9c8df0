"""The training objectives over a batch, assembled from `model.losses`: the teacher's L_t (paper
§3.2), the generator's L_s over the PPG stages and the discriminators' side of L_GAN (§3.3, §3.5).

Each returns the loss tensor to back-propagate and its terms as floats for the log.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F

from model.config import TrainConfig
from model.data import Batch
from model.geometry import warp
from model.losses import (
    discriminator_loss,
    generator_adversarial_loss,
    min_reprojection,
    partial_depth_loss,
    pseudo_depth_loss,
    smoothness,
    travel_loss,
)
from model.networks import LeadModels
from model.pose import pose_matrices, relative_poses
from model.ppg import (
    crop,
    discriminator_augment,
    generate,
    keep_measured,
    offsets,
    partial_bbox,
    relative_boxes,
    stage_boxes,
    stage_input,
    teacher_scale,
)

# Per stage, what the discriminator update scores: (RGB of the previous stage's box, the real
# depth there, the fake depth detached), each (B, C, h, w).
DiscPair = tuple[torch.Tensor, torch.Tensor, torch.Tensor]


def _mean(terms: list[torch.Tensor]) -> torch.Tensor:
    """The terms' sum, added in order, over their count."""
    total = terms[0]
    for t in terms[1:]:
        total = total + t
    return total / len(terms)


def _floats(terms: Mapping[str, torch.Tensor | float]) -> dict[str, float]:
    return {
        k: float(v.detach()) if isinstance(v, torch.Tensor) else float(v) for k, v in terms.items()
    }


def crop_partial_input(partial: torch.Tensor, keep: tuple[float, float]) -> torch.Tensor:
    """partial: (B, 1, H, W) metres, 0 = none -> the same with only a random box of each image's
    measured extent kept: height and width fractions drawn from U[keep] (independently), the box
    placed uniformly inside the extent (`extensions.loss.part_input_keep`). Uses torch's global
    RNG."""
    b, _, height, width = partial.shape
    box = partial_bbox(partial > 0)
    f = torch.empty(b, 2).uniform_(*keep)
    h = (box[:, 2] * f[:, 0]).round().long().clamp_min(1)
    w = (box[:, 3] * f[:, 1]).round().long().clamp_min(1)
    y0 = box[:, 0] + ((box[:, 2] - h + 1) * torch.rand(b)).long().clamp_max(box[:, 2] - h)
    x0 = box[:, 1] + ((box[:, 3] - w + 1) * torch.rand(b)).long().clamp_max(box[:, 3] - w)
    ys, xs = torch.arange(height), torch.arange(width)
    rows = (ys[None] >= y0[:, None]) & (ys[None] < (y0 + h)[:, None])
    cols = (xs[None] >= x0[:, None]) & (xs[None] < (x0 + w)[:, None])
    mask = (rows[:, :, None] & cols[:, None, :])[:, None].to(partial.device)
    return partial * mask.to(partial.dtype)


def teacher_losses(
    models: LeadModels, batch: Batch, cfg: TrainConfig, automask: bool | None = None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Paper Eq. L_t = w_pe L_pe + w_p L_part + w_s L_smooth, over the output scales.
    With `extensions.loss.part_input_keep` the teacher's input is a random crop of the partial
    depth (`crop_partial_input`) while L_part scores all of it. With `extensions.loss.w_travel`
    the pose network's translations are also held to the metres driven (`travel_loss`).

    automask: auto-masking on or off (None: the config's `automask`; training turns it off
    before `extensions.loss.automask_after`). Every scale's depth is upsampled to the input size
    before warping (Monodepth2's full-res multi-scale); the smoothness term is taken at the
    scale's own size with weight w_s / 2^s; the scale terms are averaged (w_s = 1/|scales| in
    Eq. L_pe).
    """
    lc, ext = cfg.loss, cfg.extensions.loss
    automask = lc.automask if automask is None else automask
    frames, aug = batch.frames, batch.frames_aug
    target = frames[:, 1]
    inp = batch.partial
    if ext.part_input_keep is not None:
        inp = crop_partial_input(batch.partial, ext.part_input_keep)
    depths = models.teacher(aug[:, 1], inp)
    poses = relative_poses(models.pose, aug[:, 0], aug[:, 1], aug[:, 2])
    T = pose_matrices(poses)
    size = tuple(target.shape[-2:])
    pe_terms, part_terms, smooth_terms = [], [], []
    for s, d in depths.items():
        full = d if s == 0 else F.interpolate(d, size=size, mode="bilinear", align_corners=False)
        with torch.autocast(full.device.type, enabled=False):
            full32 = full.float()
            warped = [
                warp(frames[:, 0].float(), full32, batch.K, T[-1].float()),
                warp(frames[:, 2].float(), full32, batch.K, T[1].float()),
            ]
        sources = [frames[:, 0], frames[:, 2]] if automask else None
        pe_terms.append(min_reprojection(target, warped, sources, lc.ssim_weight)[0])
        part_terms.append(partial_depth_loss(full, batch.partial))
        img_s = target if s == 0 else F.interpolate(target, size=tuple(d.shape[-2:]), mode="area")
        smooth_terms.append(smoothness(d, img_s) / 2**s)
    pe, part, smooth = _mean(pe_terms), _mean(part_terms), _mean(smooth_terms)
    total = lc.w_pe * pe + lc.w_part * part + lc.w_smooth * smooth
    logs = {"loss": total, "photo": pe, "partial": part, "smooth": smooth}
    if ext.w_travel > 0:
        travel = travel_loss([poses[-1][1], poses[1][1]], batch.travel)
        total = total + ext.w_travel * travel
        logs.update(loss=total, travel=travel)
    return total, _floats(logs)


def generator_losses(
    models: LeadModels, batch: Batch, cfg: TrainConfig, automask: bool | None = None
) -> tuple[torch.Tensor, dict[str, float], list[DiscPair]]:
    """Paper Eq. L_s = w_peg L_peg + w_pse L_pseudo + w_G L_GAN, averaged over the stages.

    Stage i (1..n): D_i^m by Eq. (1) from the previous stage's depth and the teacher's crop, one
    dropout sample D_i = G(RGB crop, D_i^m) (`model.ppg.stage_input`, `generate`); L_peg warps
    the full t-1/t+1 frames with D_i and the pose translation scaled by s (Eq. t-hat = t s);
    L_pseudo compares D_i with s D_blur; L_GAN's generator side scores D_i on the previous
    stage's box ("the cropped depth in this stage which aligns with RGB images of the previous
    stage is regarded as the false samples"), restricted to where the previous depth is
    defined, so stage 1's fake has the same support as its real sample, the (possibly sparse)
    partial depth. The previous stage's depth is detached: each stage learns from its input, as
    at test time.

    Extensions: with `gen_part_input_keep` the propagation starts from a random crop of the
    partial depth (`crop_partial_input`) and mixes in the teacher's depth for that crop, while
    L_pseudo's target and s stay those of the whole partial depth; `w_gen_part` adds L_part on
    each stage's depth against the whole partial depth in its crop; with `keep_measured` the
    depth passed to the next stage keeps the measurements of the propagation's input, as at test
    time (the losses score the generator's own output); with `generator_return_mask` each
    stage's generator is also given those measurements in its crop.
    Returns (loss, logs, pairs): pairs holds, per stage, the discriminator update's `DiscPair`.
    """
    lc, mc = cfg.loss, cfg.model
    ext_loss, ext_model = cfg.extensions.loss, cfg.extensions.model
    automask = lc.automask if automask is None else automask
    frames, aug, K = batch.frames, batch.frames_aug, batch.K
    rgb, rgb_aug, partial = frames[:, 1], aug[:, 1], batch.partial
    with torch.no_grad():
        teacher_depth = models.teacher(rgb_aug, partial)[0].float()
        s = teacher_scale(teacher_depth, partial)
        pseudo = s.view(-1, 1, 1, 1) * teacher_depth
        T = pose_matrices(relative_poses(models.pose, aug[:, 0], aug[:, 1], aug[:, 2]), s)
        partial_in, teacher_in = partial, teacher_depth
        if ext_loss.gen_part_input_keep is not None:
            partial_in = crop_partial_input(partial, ext_loss.gen_part_input_keep)
            teacher_in = models.teacher(rgb_aug, partial_in)[0].float()
    boxes = stage_boxes(partial_in > 0, mc.n_stages)
    prev = crop(partial_in, boxes[0])
    peg_terms, pse_terms, adv_terms, part_terms = [], [], [], []
    pairs = []
    for i in range(1, mc.n_stages + 1):
        stage = stage_input(i, boxes, prev, rgb_aug, partial_in, teacher_in)
        b = stage.box
        d_i = generate(models.generator, stage, 1, ext_model.generator_return_mask)[0]
        off = offsets(b, device=rgb.device)
        with torch.autocast(d_i.device.type, enabled=False):
            d32 = d_i.float()
            warped = [
                warp(frames[:, 0].float(), d32, K, T[-1].float(), off),
                warp(frames[:, 2].float(), d32, K, T[1].float(), off),
            ]
        sources = [crop(frames[:, 0], b), crop(frames[:, 2], b)] if automask else None
        peg_terms.append(min_reprojection(crop(rgb, b), warped, sources, lc.ssim_weight)[0])
        pse = pseudo_depth_loss(
            d_i,
            crop(pseudo, b),
            lc.pseudo_ssim_weight,
            min_depth=mc.min_depth,
            max_depth=mc.max_depth,
        )
        pse_terms.append(pse)
        if ext_loss.w_gen_part > 0:
            part_terms.append(partial_depth_loss(d_i, crop(partial, b)))
        rgb_prev = crop(rgb, boxes[i - 1])
        fake = crop(d_i, relative_boxes(boxes[i - 1], b)) * (prev > 0)
        fr, fd = discriminator_augment(rgb_prev, fake, lc.disc_depth_scale, lc.disc_size_scale)
        adv_terms.append(generator_adversarial_loss(models.discs[i - 1](fr, fd)))
        pairs.append((rgb_prev, prev, fake.detach()))
        prev = d_i.detach()
        if ext_model.keep_measured:
            # The measurements the propagation started from (partial_in), as at test time.
            prev = keep_measured(prev, stage.partial)
    peg, pse, adv = _mean(peg_terms), _mean(pse_terms), _mean(adv_terms)
    total = lc.w_peg * peg + lc.w_pseudo * pse + lc.w_gan * adv
    logs = {"loss": total, "photo": peg, "pseudo": pse, "adv": adv, "scale": s.mean()}
    if part_terms:
        part = _mean(part_terms)
        total = total + ext_loss.w_gen_part * part
        logs.update(loss=total, partial=part)
    return total, _floats(logs), pairs


def discriminator_losses(
    models: LeadModels, pairs: list[DiscPair], cfg: TrainConfig
) -> torch.Tensor:
    """Paper Eq. L_GAN, the discriminators' side, with the §3.3 scheme: at stage i the previous
    stage's depth is real and this stage's is fake, each with its own random depth scale and size
    (`discriminator_augment`)."""
    lc = cfg.loss
    terms = []
    for disc, (rgb, real, fake) in zip(models.discs, pairs):
        rr, rd = discriminator_augment(rgb, real, lc.disc_depth_scale, lc.disc_size_scale)
        fr, fd = discriminator_augment(rgb, fake, lc.disc_depth_scale, lc.disc_size_scale)
        terms.append(discriminator_loss(disc(rr, rd), disc(fr, fd)))
    return _mean(terms)
