"""How a trained generator's stages move the scale: per PPG stage, Eq. (1)'s ratio and the
generator's output against the teacher scaled by the partial depth.

    .venv/bin/python bench/bench_stages.py RUN/model.pt DS [--captures s11,s12,s13] [--stride 6]
        [--composition pdc|mean] [--keep config|on|off]

For every scored test frame (of the listed captures, every --stride-th) the propagation of
`model.ppg.propagate` with the model's own settings (the PDC composition, or the samples' mean
with --composition mean; `keep_measured` as configured, or forced by --keep on|off) is rerun
stage by stage, and per stage i the per-frame medians are taken of:

- overlap/s: Eq. (1)'s "overlap" ratio median(D_{i-1} > 0) / median(D_i^b over D_{i-1} > 0)
  divided by s, the teacher scale from the partial depth (`model.ppg.teacher_scale`): 1 when
  the previous stage kept the partial depth's scale; used/s: the ratio the model's own
  `mix_support` applied (1 at every stage for "measured");
- out/sDt crop, out/sDt new: D_i / (s D_t) over the stage crop and over the pixels with no
  D_{i-1} (the ring new at this stage; at stage 1 also box 0's pixels without a return): the
  generator's drift from the scaled teacher it is trained towards (L_pseudo);
- out/in old: D_i / D_i^m where D_{i-1} is defined: how much the stage changes what it was given;
- out/meas and within 25 %: D_i against the measured depth on the returns in the crop.

The table prints the median over frames of each per-frame median. Network resolution; no
ground truth is used. This is the measurement behind the README's paragraph on the per-stage
scale (seed-2 runs of the `cpu` preset).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

COLUMNS = (
    "overlap/s",
    "used/s",
    "out/sDt crop",
    "out/sDt new",
    "out/in old",
    "out/meas",
    "within 25 %",
)


def stage_rows(model, rgb, part, composition: str, keep: bool) -> list[dict[str, float]]:
    """One frame (network-size tensors, batch 1) -> per stage the per-frame medians.

    composition: "pdc" (Eq. 4) or "mean" (the samples' mean, the STN+PPG row); keep: whether
    each stage passes on the measured depth (`model.ppg.keep_measured`).
    The loop is `model.ppg.propagate`'s, written out because the
    columns need what it does not return: each stage's mix and its output before
    `keep_measured` replaces the returns (with which out/meas would be 1 by construction)."""
    import torch

    from model.pdc import pdc_select
    from model.ppg import (
        crop,
        keep_measured,
        median_ratio_mix,
        pad_into,
        stage_boxes,
        teacher_scale,
    )
    from model.stagenorm import set_stage

    mc = model.config.model
    teacher = model.teacher(rgb, part)[0]
    s = float(teacher_scale(teacher, part)[0])
    boxes = stage_boxes(part > 0, mc.n_stages)
    prev = crop(part, boxes[0])
    rows = []

    def med(x: torch.Tensor) -> float:
        # The median of the logs: an even count takes the geometric mean of the middle pair
        # (`masked_median` takes their arithmetic mean).
        return float(x.log().float().quantile(0.5).exp()) if x.numel() else math.nan

    for i in range(1, mc.n_stages + 1):
        b = boxes[i]
        prev_pad = pad_into(prev, boxes[i - 1], b)
        blur, rgb_i, part_i = crop(teacher, b), crop(rgb, b), crop(part, b)
        old = prev_pad > 0
        overlap, _ = median_ratio_mix(prev_pad, blur, "overlap")
        scaled, mixed = median_ratio_mix(prev_pad, blur, mc.mix_support, part_i)
        n = mc.n_samples
        set_stage(model.generator, i - 1)
        returns = part_i.repeat(n, 1, 1, 1) if mc.generator_return_mask else None
        out = model.generator(rgb_i.repeat(n, 1, 1, 1), mixed.repeat(n, 1, 1, 1), returns)[0]
        samples = out.view(n, 1, *out.shape[1:])
        if composition == "mean":
            d = samples.mean(dim=0)
        else:
            d = pdc_select(samples, prev_pad, part_i, mc.pdc_lambda)
        meas = part_i > 0
        rel = (d / (s * blur))[0, 0]
        err = (d[meas] / part_i[meas]).log().abs()
        rows.append(
            {
                "overlap/s": med((overlap / blur).flatten()) / s,
                "used/s": med((scaled / blur).flatten()) / s,
                "out/sDt crop": med(rel.flatten()),
                "out/sDt new": med(rel[~old[0, 0]]),
                "out/in old": med((d / mixed)[old]),
                "out/meas": med(d[meas] / part_i[meas]),
                "within 25 %": float((err < math.log(1.25)).float().mean()),  # NaN: no return
            }
        )
        prev = keep_measured(d, part_i) if keep else d
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="a lead-train model.pt or step_*.pt")
    ap.add_argument("dataset", type=Path, help="a lead-build-dataset folder")
    ap.add_argument("--split", default="test")
    ap.add_argument("--captures", default="s11,s12,s13", help="source captures to score")
    ap.add_argument("--stride", type=int, default=6, help="every k-th frame (near-duplicates)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--composition", choices=("pdc", "mean"), default="pdc", help="Eq. 4, or the mean"
    )
    ap.add_argument(
        "--keep",
        choices=("config", "on", "off"),
        default="config",
        help="pass the measured depth on at every stage: as the model's keep_measured, or forced",
    )
    args = ap.parse_args()
    if args.stride < 1:
        raise SystemExit(f"bench_stages: --stride must be >= 1, got {args.stride}")

    import torch
    from rich.progress import track
    from scored_frames import open_scored

    from model.inference import to_network

    torch.set_num_threads(args.threads)
    model, source = open_scored(
        "bench_stages", args.checkpoint, args.dataset, args.split, args.captures, args.stride
    )
    mc = model.config.model
    keep = mc.keep_measured if args.keep == "config" else args.keep == "on"
    frames = []
    with torch.no_grad():
        for j in track(range(len(source)), description="frames", transient=True):
            sample = source.sample(j)
            rgb, part = to_network(model, sample.image, sample.partial_depth)
            torch.manual_seed(args.seed * 1_000_003 + j)
            frames.append(stage_rows(model, rgb, part, args.composition, keep))
    comp = "PDC" if args.composition == "pdc" else "mean"
    print(
        f"{args.checkpoint}: {len(frames)} frames, mix_support {mc.mix_support}, "
        f"keep {keep} (keep_measured {mc.keep_measured}), {comp} of {mc.n_samples} samples"
    )
    print("stage " + "".join(f"{c:>14}" for c in COLUMNS))
    for i in range(mc.n_stages):
        vals = [np.nanmedian([f[i][c] for f in frames]) for c in COLUMNS]
        print(f"{i + 1:5d} " + "".join(f"{v:14.3f}" for v in vals))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
