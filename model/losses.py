"""Training losses (paper §3.5, with Monodepth2's definitions where the paper builds on it).

Shapes: images (B, 3, H, W) in [0, 1]; depths (B, 1, H, W) metres, 0 = invalid in partial maps.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def ssim_distance(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(1 - SSIM) / 2 in [0, 1], per pixel and channel, over 3x3 reflection-padded windows
    (Monodepth2 `SSIM`, C1 = 0.01^2, C2 = 0.03^2 for signals in [0, 1])."""
    c1, c2 = 0.01**2, 0.03**2
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
    return torch.clamp((1 - num / den) / 2, 0, 1)


def appearance_error(pred: torch.Tensor, target: torch.Tensor, ssim_weight: float) -> torch.Tensor:
    """Paper Eq. F(I', I) = alpha/2 (1 - SSIM) + (1 - alpha) |I' - I|, channel-averaged ->
    (B, 1, H, W). With alpha = 0.85 this is Monodepth2's photometric error (its SSIM term is
    already (1 - SSIM)/2); the paper writes the L1 weight as 1 and the SSIM weight as alpha/2,
    and we keep Monodepth2's convex weights, which the paper's teacher is "based on"."""
    l1 = (pred - target).abs().mean(1, keepdim=True)
    ssim = ssim_distance(pred, target).mean(1, keepdim=True)
    return ssim_weight * ssim + (1 - ssim_weight) * l1


def min_reprojection(
    target: torch.Tensor,
    warped: list[torch.Tensor],
    sources: list[torch.Tensor] | None,
    ssim_weight: float = 0.85,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel minimum over the t-1/t+1 reprojection errors, with auto-masking.

    Paper Eq. L_pe = sum_s w_s min_{i in {-1,1}} F(I(t+i), I(t)). Auto-masking (Monodepth2):
    the identity errors of the *unwarped* sources (`sources`; their crops aligned with `target`)
    join the minimum, with 1e-5 noise to break ties, so pixels that do not move relative to the
    camera (static frames, objects moving with us) drop out. `sources=None` disables it.
    Returns (scalar loss, (B, 1, H, W) bool mask of the pixels where a warped source won).
    """
    reproj = torch.cat([appearance_error(w, target, ssim_weight) for w in warped], dim=1)
    if sources is None:
        err = reproj.min(dim=1, keepdim=True).values
        return err.mean(), torch.ones_like(err, dtype=torch.bool)
    ident = torch.cat([appearance_error(s, target, ssim_weight) for s in sources], dim=1)
    ident = ident + torch.randn_like(ident) * 1e-5
    combined = torch.cat([ident, reproj], dim=1)
    err, idx = combined.min(dim=1, keepdim=True)
    return err.mean(), idx >= ident.shape[1]


def smoothness(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness, paper Eq. L_smooth = |dx D| e^{-|dx I|} + |dy D| e^{-|dy I|}.

    Taken on inverse depth divided by its per-image mean, as Monodepth2 does (`get_smooth_loss`
    on mean-normalised disparity), so the term neither prefers shrinking the depth nor depends
    on the scene's scale. image: (B, 3, h, w) at the depth's resolution.
    """
    disp = 1.0 / depth
    disp = disp / disp.mean(dim=(2, 3), keepdim=True).clamp_min(1e-7)
    gx = (disp[..., :, :-1] - disp[..., :, 1:]).abs()
    gy = (disp[..., :-1, :] - disp[..., 1:, :]).abs()
    ix = (image[..., :, :-1] - image[..., :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[..., :-1, :] - image[..., 1:, :]).abs().mean(1, keepdim=True)
    return (gx * torch.exp(-ix)).mean() + (gy * torch.exp(-iy)).mean()


def partial_depth_loss(depth: torch.Tensor, partial: torch.Tensor) -> torch.Tensor:
    """Paper Eq. L_part: L1 between the predicted depth and the partial depth on its valid pixels.

    The printed equation (|D_s - sign(D_part)|) is garbled; we read it as |(D_s - D_part)
    sign(D_part)|, the L1 on the measured pixels. Each image's L1 is divided by its mean measured
    depth so the weight does not depend on the scene's range (a 150 m street and a 10 m yard
    weigh alike). Images without measurements contribute 0.
    depth, partial: (B, 1, H, W) metres at the same resolution.
    """
    valid = (partial > 0).to(depth.dtype)
    n = valid.sum(dim=(1, 2, 3))
    l1 = ((depth - partial).abs() * valid).sum(dim=(1, 2, 3)) / n.clamp_min(1)
    mean_part = (partial * valid).sum(dim=(1, 2, 3)) / n.clamp_min(1)
    per_image = torch.where(n > 0, l1 / mean_part.clamp_min(1e-6), torch.zeros_like(l1))
    return per_image.mean()


def travel_loss(translations: list[torch.Tensor], travel: torch.Tensor) -> torch.Tensor:
    """The pose network's translation against the distance driven (the velocity supervision of
    PackNet-SfM, Guizilini et al. 2020): the mean of | |t_k| - d_k | over the frame pairs whose
    distance is known, 0 when none is. It fixes the translation's metric scale, which the
    photometric loss leaves free, and through it the scale of the depth it supervises.

    translations: [t-1 -> t, t -> t+1], each (B, 3) metres (the order of `travel`'s columns);
    travel: (B, 2) metres driven, NaN = unknown.
    """
    norms = torch.stack([t.float().norm(dim=1) for t in translations], dim=1)  # (B, 2)
    known = torch.isfinite(travel)
    err = (norms - torch.nan_to_num(travel)).abs() * known
    return err.sum() / known.sum().clamp_min(1)


def pseudo_depth_loss(
    depth: torch.Tensor,
    pseudo: torch.Tensor,
    ssim_weight: float,
    *,
    min_depth: float,
    max_depth: float,
) -> torch.Tensor:
    """Paper Eq. L_pseudo = F(crop(D_pseudo), D_s) with an SSIM-heavy F ("we expect PPG can learn
    the structure of the depth map from D_pseudo instead of the value. Thus in L_pseudo, the
    weight of SSIM term is larger").

    F's SSIM constants assume signals in [0, 1], so both maps are compared as log depth, shifted
    by the pseudo depth's per-image mean log and divided by log(max_depth / min_depth), around
    0.5: a scale common to both maps cancels (structure, not value), and a 10 m facade's
    structure weighs as much as a 300 m hill's. (Dividing depth by its per-image maximum, as we
    first did, put a street's near half below 0.05 of the range, where SSIM's constants hide its
    structure.)
    depth, pseudo: (B, 1, h, w) metres, positive.
    """
    span = math.log(max_depth / min_depth)
    log_p = torch.log(pseudo.detach().clamp_min(1e-6))
    shift = log_p.mean(dim=(1, 2, 3), keepdim=True)
    enc_d = 0.5 + (torch.log(depth.clamp_min(1e-6)) - shift) / span
    enc_p = 0.5 + (log_p - shift) / span
    return appearance_error(enc_d, enc_p, ssim_weight).mean()


def discriminator_loss(real_logits: torch.Tensor, fake_logits: torch.Tensor) -> torch.Tensor:
    """Paper Eq. L_GAN, the discriminator's side: maximise log D(real) + log(1 - D(fake)),
    i.e. minimise the binary cross-entropy with targets 1 and 0."""
    real = F.binary_cross_entropy_with_logits(real_logits, torch.ones_like(real_logits))
    fake = F.binary_cross_entropy_with_logits(fake_logits, torch.zeros_like(fake_logits))
    return real + fake


def generator_adversarial_loss(fake_logits: torch.Tensor) -> torch.Tensor:
    """The generator's side of L_GAN in the non-saturating form (-log D(G(z)), Goodfellow et al.
    2014), which has the same fixed point as minimising log(1 - D(G(z))) but usable gradients
    early in training."""
    return F.binary_cross_entropy_with_logits(fake_logits, torch.ones_like(fake_logits))
