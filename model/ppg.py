"""PPG, the propagative probabilistic generator (paper §3.3): stage crops, the median-ratio
mixing of Eq. (1), the per-stage discriminators and their training augmentation, one stage of
the propagation (`stage_input`, `generate`, `compose`: what training, test-time propagation and
the benchmark's per-stage breakdown all run) and the multi-stage propagation used at test time.

Crop boxes are (B, 4) int64 tensors [y0, x0, h, w] in full-image pixels; within one stage every
sample of a batch has the same (h, w), so crops stack into one tensor.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from model.pdc import pdc_select, uncertainty
from model.stagenorm import set_stage
from model.stn import DepthNet, encode_depth, normalise_rgb

# The smallest crop the U-Net takes: at 1/32 it must still be 2 px for the decoder's
# reflection padding.
MIN_STAGE_SIZE = 64


def masked_median(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-image median of x over mask (both (B, 1, h, w)) -> (B,); NaN where mask is empty.
    The two middle values are averaged (numpy's convention, as in `model.metrics`)."""
    vals = torch.where(mask, x, torch.full_like(x, float("nan"))).flatten(1).float()
    return torch.nanquantile(vals, 0.5, dim=1).to(x.dtype)


def partial_bbox(valid: torch.Tensor) -> torch.Tensor:
    """valid: (B, 1, H, W) bool -> (B, 4) [y0, x0, h, w] bounding boxes of the measured pixels.
    An image with no measurement gets a 1x1 box at its centre."""
    b, _, height, width = valid.shape
    rows, cols = valid.any(dim=3)[:, 0], valid.any(dim=2)[:, 0]  # (B, H), (B, W)
    out = torch.zeros(b, 4, dtype=torch.long)
    for k in range(b):
        r, c = torch.nonzero(rows[k]).flatten(), torch.nonzero(cols[k]).flatten()
        if r.numel() == 0:
            out[k] = torch.tensor([height // 2, width // 2, 1, 1])
        else:
            out[k] = torch.stack([r[0], c[0], r[-1] - r[0] + 1, c[-1] - c[0] + 1]).cpu()
    return out


def stage_boxes(
    valid: torch.Tensor, n_stages: int, min_size: int = MIN_STAGE_SIZE
) -> list[torch.Tensor]:
    """The n_stages + 1 nested crops: box 0 holds the partial depth, box n_stages is the image.

    Paper §3.3: "we gradually expand the propagation area"; the crop of stage i "is a little
    larger" than that of stage i-1 and the last one is the whole image. We grow height and width
    linearly from the partial-depth box to the image over the stages, centred on each image's
    partial-depth box and shifted inside the image (which keeps every box inside the next).
    Sizes are common to the batch (box 0 takes the batch's largest partial box) so crops stack;
    stages >= 1 are at least `min_size` pixels a side (or the image size).
    """
    _, _, height, width = valid.shape
    bbox = partial_bbox(valid)
    h0, w0 = int(bbox[:, 2].max()), int(bbox[:, 3].max())
    cy = bbox[:, 0].double() + bbox[:, 2].double() / 2
    cx = bbox[:, 1].double() + bbox[:, 3].double() / 2
    boxes = []
    for i in range(n_stages + 1):
        f = i / n_stages
        h = round(h0 + (height - h0) * f)
        w = round(w0 + (width - w0) * f)
        if i > 0:
            h, w = max(h, min(min_size, height)), max(w, min(min_size, width))
        y0 = torch.clamp(torch.round(cy - h / 2).long(), 0, height - h)
        x0 = torch.clamp(torch.round(cx - w / 2).long(), 0, width - w)
        boxes.append(torch.stack([y0, x0, torch.full_like(y0, h), torch.full_like(x0, w)], dim=1))
    return boxes


def crop(x: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """x: (B, C, H, W), boxes: (B, 4) with a common size -> (B, C, h, w)."""
    h, w = int(boxes[0, 2]), int(boxes[0, 3])
    return torch.stack(
        [
            x[k, :, int(y) : int(y) + h, int(x0) : int(x0) + w]
            for k, (y, x0, _, _) in enumerate(boxes)
        ]
    )


def relative_boxes(inner: torch.Tensor, outer: torch.Tensor) -> torch.Tensor:
    """The inner boxes in the coordinates of the outer crops."""
    rel = inner.clone()
    rel[:, :2] -= outer[:, :2]
    return rel


def pad_into(x: torch.Tensor, inner: torch.Tensor, outer: torch.Tensor) -> torch.Tensor:
    """Paper §3.3: "in stage i, D_{i-1} will be padded to the same size as D_i^b". x: (B, C, h, w)
    the crop at `inner` -> (B, C, H_o, W_o) zeros with x placed where `inner` lies in `outer`."""
    ho, wo = int(outer[0, 2]), int(outer[0, 3])
    out = x.new_zeros(x.shape[0], x.shape[1], ho, wo)
    rel = relative_boxes(inner, outer)
    h, w = x.shape[-2:]
    for k in range(x.shape[0]):
        y, x0 = int(rel[k, 0]), int(rel[k, 1])
        out[k, :, y : y + h, x0 : x0 + w] = x[k]
    return out


def offsets(boxes: torch.Tensor, dtype=torch.float32, device=None) -> torch.Tensor:
    """(B, 2) crop origins (x0, y0) for `model.geometry.warp`."""
    return boxes[:, [1, 0]].to(dtype=dtype, device=device)


def median_ratio_mix(
    previous: torch.Tensor, blur: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Paper Eq. (1):

        D_i^s = median(D_{i-1} > 0) / median(D_i^b > 0) * D_i^b
        D_i^m = (1 - sgn(D_{i-1})) D_i^s + sgn(D_{i-1}) D_{i-1}

    previous: D_{i-1} padded to this stage (0 = undefined); blur: D_i^b, the teacher's depth
    cropped to this stage; both (B, 1, h, w) metres. Returns (D_i^s, D_i^m).

    "median(X > 0)" is the median of X's positive values. The teacher's depth is positive
    everywhere, so read literally its median would run over the whole stage crop while the
    numerator's runs over the previous crop: a ratio of medians of different regions, not a
    scale. We take the teacher's median over the pixels where D_{i-1} > 0, exactly as the
    paper's pseudo-depth scale does (Eq. s = median(D_part > 0) / median(D_t sgn(D_part))): the
    reading under which a teacher with the right relative depth is rescaled exactly. If D_{i-1}
    has no positive pixel the ratio is 1.
    """
    prev_on = previous > 0
    num, den = masked_median(previous, prev_on), masked_median(blur, prev_on)
    ratio = torch.where(torch.isfinite(num / den), num / den, torch.ones_like(num))
    scaled = ratio.view(-1, 1, 1, 1) * blur
    sgn = prev_on.to(blur.dtype)
    return scaled, (1 - sgn) * scaled + sgn * previous


def teacher_scale(teacher_depth: torch.Tensor, partial: torch.Tensor) -> torch.Tensor:
    """Paper Eq. s = median(D_part > 0) / median(D_t sgn(D_part)): the factor that brings the
    teacher's depth (and the pose network's translations, Eq. t-hat = t s) to the partial depth's
    metric scale. (B, 1, H, W) each -> (B,); 1 where there is no partial depth."""
    on = partial > 0
    s = masked_median(partial, on) / masked_median(teacher_depth, on)
    return torch.where(torch.isfinite(s), s, torch.ones_like(s))


def keep_measured(depth: torch.Tensor, partial: torch.Tensor) -> torch.Tensor:
    """depth, partial: (B, 1, h, w) metres, 0 = no measurement -> depth with the measured
    pixels replaced by their measurement (`extensions.model.keep_measured`; not in the paper,
    whose Eq. (4) only pulls each stage's choice towards the partial depth).

    The generator does not learn to copy the measured depth it is given, and a LiDAR extender has
    no reason to replace a return by a guess; keeping the returns at every stage also hands the
    next stage exact depth to propagate from. It applies to both generator compositions (the
    sample mean and Eq. 4), so the ablation compares them on equal terms; with it, Eq. 4's pull
    towards the partial depth is moot and what it adds over the mean is only its pull towards
    the previous stage.
    """
    return torch.where(partial > 0, partial, depth)


class Discriminator(nn.Module):
    """PatchGAN-style critic on an RGB-D crop: (B, 3, h, w) RGB in [0, 1] + (B, 1, h, w) depth,
    metres -> (B,) logits (the mean of the patch logits, so any crop size works)."""

    def __init__(self, width: int = 32, min_depth: float = 0.1, max_depth: float = 100.0) -> None:
        super().__init__()
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        layers, cin = [], 5
        for k in range(3):
            cout = width * 2**k
            layers += [
                nn.Conv2d(cin, cout, 4, stride=2, padding=1),
                nn.LeakyReLU(0.2, inplace=True),
            ]
            cin = cout
        layers.append(nn.Conv2d(cin, 1, 3, padding=1))
        self.net = nn.Sequential(*layers)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        x = torch.cat(
            [normalise_rgb(rgb), encode_depth(depth, self.min_depth, self.max_depth)], dim=1
        )
        return self.net(x).mean(dim=(1, 2, 3))


def discriminator_augment(
    rgb: torch.Tensor,
    depth: torch.Tensor,
    depth_scale: tuple[float, float] = (0.8, 1.2),
    size_scale: tuple[float, float] = (0.5, 1.8),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Paper Eq. (3) and the text after it: D^t_i = S D_{i-1}, D^f_i = S D_i with S ~ U[0.8, 1.2],
    and the RGB-D pair resized by S_size ~ U[0.5, 1.8], "forc[ing] the discriminator to learn
    the structural mapping relation between RGB and depth, while ignoring the different scales
    and sizes among different levels". S is drawn per image; S_size per call (one batch, one
    size). Depth is resized with nearest so sparse maps stay sparse. Uses torch's global RNG.
    """
    b = depth.shape[0]
    s = torch.empty(b, 1, 1, 1, device=depth.device).uniform_(*depth_scale).to(depth.dtype)
    size = float(torch.empty(1).uniform_(*size_scale))
    h, w = depth.shape[-2:]
    # At least 8 px a side: the three stride-2 convolutions still leave one patch.
    out = (max(8, round(h * size)), max(8, round(w * size)))
    rgb = F.interpolate(rgb, size=out, mode="bilinear", align_corners=False)
    depth = F.interpolate(depth * s, size=out, mode="nearest")
    return rgb, depth


@dataclass(frozen=True)
class StageInput:
    """What stage i (1..n) of the propagation works on (paper §3.3): crops of its box, each
    (B, C, h_i, w_i). rgb: in [0, 1]; partial: the partial depth, metres, 0 = none; blur: D_i^b,
    the teacher's depth; previous: D_{i-1} padded into the box (0 = undefined); scaled, mixed:
    D_i^s and D_i^m of Eq. (1). box: (B, 4) [y0, x0, h, w] in full-image pixels."""

    index: int
    box: torch.Tensor
    rgb: torch.Tensor
    partial: torch.Tensor
    blur: torch.Tensor
    previous: torch.Tensor
    scaled: torch.Tensor
    mixed: torch.Tensor


def stage_input(
    index: int,
    boxes: list[torch.Tensor],
    previous: torch.Tensor,
    rgb: torch.Tensor,
    partial: torch.Tensor,
    teacher_depth: torch.Tensor,
) -> StageInput:
    """Stage `index`'s input: D_{i-1} (`previous`, the (B, 1, h, w) crop at boxes[index - 1])
    padded into boxes[index] and mixed by Eq. (1) with the crop of the teacher's depth.
    rgb (B, 3, H, W), partial and teacher_depth (B, 1, H, W): full images."""
    box = boxes[index]
    padded = pad_into(previous, boxes[index - 1], box)
    blur = crop(teacher_depth, box)
    scaled, mixed = median_ratio_mix(padded, blur)
    return StageInput(index, box, crop(rgb, box), crop(partial, box), blur, padded, scaled, mixed)


def generate(
    generator: DepthNet, stage: StageInput, n_samples: int, return_mask: bool = False
) -> torch.Tensor:
    """The generator on a stage's (RGB crop, D_i^m), `n_samples` dropout samples in one batched
    call -> (N, B, 1, h, w) metres. The generator normalises with the stage's own BatchNorm
    statistics (`model.stagenorm`; a no-op without them); with `return_mask` it is also given the
    stage's returns (`extensions.model.generator_return_mask`)."""
    set_stage(generator, stage.index - 1)
    rgb, mixed = stage.rgb, stage.mixed
    returns = stage.partial if return_mask else None
    if n_samples > 1:
        rgb, mixed = rgb.repeat(n_samples, 1, 1, 1), mixed.repeat(n_samples, 1, 1, 1)
        returns = None if returns is None else returns.repeat(n_samples, 1, 1, 1)
    out = generator(rgb, mixed, returns)[0]
    return out.view(n_samples, stage.rgb.shape[0], *out.shape[1:])


# The three test-time compositions, one per ablation row of the paper (Tab. 5):
# "stn": D_i = D_i^m (Eq. 1 alone, the teacher propagated stage by stage with no generator);
# "mean": the generator's N dropout samples averaged (STN+PPG, "adds the distribution
#   generation"); "pdc": the samples composed per pixel by Eq. (4) (STN+PPG+PDC).
COMPOSITIONS = ("stn", "mean", "pdc")


def compose(samples: torch.Tensor, stage: StageInput, composition: str, lam: float) -> torch.Tensor:
    """A generator composition's D_i from the stage's samples (N, B, 1, h, w): their mean, or
    Eq. (4)'s per-pixel choice ("pdc") -> (B, 1, h, w) metres."""
    if composition == "mean":
        return samples.mean(dim=0)
    return pdc_select(samples, stage.previous, stage.partial, lam)


@dataclass(frozen=True)
class Propagation:
    """The result of the multi-stage propagation for a batch.

    depth: (B, 1, H, W) metres, the last stage's depth (the whole image);
    uncertainty: (B, 1, H, W) metres, the last stage's samples' std, or None without samples;
    stages: per stage i = 1..n the (B, 1, h_i, w_i) refined depth D_i; boxes: the n + 1 boxes;
    inputs: per stage its `StageInput`; composed: per stage the composition before
    `keep_measured` (D_i itself without `keep`).
    """

    depth: torch.Tensor
    uncertainty: torch.Tensor | None
    stages: list[torch.Tensor]
    boxes: list[torch.Tensor]
    inputs: list[StageInput]
    composed: list[torch.Tensor]


@torch.no_grad()
def propagate(
    generator: DepthNet | None,
    rgb: torch.Tensor,
    partial: torch.Tensor,
    teacher_depth: torch.Tensor,
    n_stages: int = 5,
    n_samples: int = 5,
    lam: float = 1.0,
    composition: str = "pdc",
    keep: bool = False,
    return_mask: bool = False,
) -> Propagation:
    """Propagate the partial depth over the image (paper §3.3-3.4).

    rgb: (B, 3, H, W) in [0, 1]; partial: (B, 1, H, W) metres, 0 = none; teacher_depth: the
    teacher's (B, 1, H, W) full-resolution depth (D_blur). D_0 is the partial depth in box 0;
    stage i mixes D_{i-1} with the teacher's crop by Eq. (1) (`stage_input`), samples the
    generator n_samples times on (RGB crop, D_i^m) (`generate`) and composes the samples into
    D_i (`compose`). With `keep`, each generator stage's D_i keeps the measured depth
    (`keep_measured`); `return_mask` as in `generate`.
    """
    if composition not in COMPOSITIONS:
        raise ValueError(f"composition must be one of {COMPOSITIONS}, got {composition!r}")
    if composition != "stn" and generator is None:
        raise ValueError(f"composition {composition!r} needs a generator")
    boxes = stage_boxes(partial > 0, n_stages)
    prev = crop(partial, boxes[0])
    stages, inputs, composed, unc = [], [], [], None
    for i in range(1, n_stages + 1):
        stage = stage_input(i, boxes, prev, rgb, partial, teacher_depth)
        if generator is None or composition == "stn":
            prev = stage.mixed
        else:
            samples = generate(generator, stage, n_samples, return_mask)
            unc = uncertainty(samples)
            prev = compose(samples, stage, composition, lam)
        inputs.append(stage)
        composed.append(prev)
        if keep and composition != "stn":
            prev = keep_measured(prev, stage.partial)
        stages.append(prev)
    return Propagation(prev, unc, stages, boxes, inputs, composed)
