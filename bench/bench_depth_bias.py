"""Where a trained teacher's depth is biased: by ground-truth depth band, the teacher's depth
and the teacher scaled by the partial depth (s D_t, MonoDepth2-P) against the ground truth, and
the network-size partial depth it is given against the ground truth of the same cells.

    .venv/bin/python bench/bench_depth_bias.py RUN/model.pt DS [--captures s11,s12,s13]
        [--stride 6] [--generator [--scale P|none]]

For every scored frame (of the listed captures, every --stride-th) and band, the median of
log(x / GT) over the band's valid ground-truth pixels is taken; the table prints exp of the
median over frames (1 = unbiased, 0.8 = 20 % too near). Rows:

- returns (full res): the partial depth against the ground truth at the same pixels;
- returns (network): `model.data.resize_sparse_depth` (the nearest return per network cell)
  against the median ground truth of the cell: what pooling adds to the input's bias;
- D_t, s D_t: the teacher's depth, upsampled to the image as `lead-eval` does, and scaled by
  s = `model.ppg.teacher_scale` (the MonoDepth2-P row's P scaling).

The median s over the frames is printed too. With --generator a second table compares, at the
network cells that hold a return and by the return's depth, what each propagation makes of the
return it is given (the paper's compositions, without `keep_measured`): s D_t, STN+PPG (the
mean of the generator's samples) and STN+PPG+PDC, as the median ratio to the return and the
fraction within 25 % of it (delta1 against the return). A third table scores the pixels
outside the input footprint (`model.metrics.input_footprint`) by ground-truth depth band, as
the median ratio to the ground truth and delta1 (pooled over the frames' pixels, not averaged
per image as `lead-eval` does): MonoDepth2-P (s D_t), STN (Eq. 1 alone) and the two generator
compositions, each upsampled and P-scaled as `lead-eval` scores them (`--scale none`: as
predicted, unscaled), and after it the median over frames of each row's P factor. It shows in
which depth band a generator gains or loses against its teacher beyond the LiDAR's field of
view, and how much of that the P factor, set by the pixels the LiDAR covers, brings. The
generator's dropout masks are drawn from a fixed seed, so a rerun prints the same figures.

These are the measurements behind the closing notes of the sessions that found the teacher
compressing depth beyond 60 m (seed-1 and seed-2 runs of the `cpu` preset) and the generator's
mean as far from the far returns it is given as the scaled teacher is.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

BANDS = ((0, 15), (15, 30), (30, 60), (60, 120), (120, 500))  # metres, (lo, hi]
ROWS = ("returns (full res)", "returns (network)", "D_t", "s D_t")
AT_RETURNS = ("s D_t", "STN+PPG", "STN+PPG+PDC")  # the second table's rows (--generator)
# The third table's rows (--generator): lead-eval's row name -> predict_network's composition.
OUTSIDE = {"MonoDepth2-P": "teacher", "STN": "stn", "STN+PPG": "mean", "STN+PPG+PDC": "pdc"}


def cell_median_gt(gt: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w) metres, 0 = invalid -> (height, width): the median of the valid pixels whose
    centre lands in each cell (the cells of `resize_sparse_depth`), 0 where none does."""
    h, w = gt.shape
    v, u = np.nonzero(gt > 0)
    ty = np.minimum(((v + 0.5) * height / h).astype(np.int64), height - 1)
    tx = np.minimum(((u + 0.5) * width / w).astype(np.int64), width - 1)
    cell = ty * width + tx
    order = np.lexsort((gt[v, u], cell))  # by cell, then by depth
    cell, vals = cell[order], gt[v, u][order]
    starts = np.r_[0, np.flatnonzero(np.diff(cell)) + 1]
    counts = np.diff(np.r_[starts, len(cell)])
    lo = vals[starts + (counts - 1) // 2]
    hi = vals[starts + counts // 2]
    out = np.zeros(height * width, np.float32)
    out[cell[starts]] = (lo + hi) / 2
    return out.reshape(height, width)


def band_biases(pred: np.ndarray, gt: np.ndarray) -> list[float]:
    """Per band, the median log(pred / gt) over the pixels where both are positive (NaN: under
    20 pixels)."""
    ok = (pred > 0) & (gt > 0)
    out = []
    for lo, hi in BANDS:
        m = ok & (gt > lo) & (gt <= hi)
        out.append(float(np.median(np.log(pred[m] / gt[m]))) if m.sum() >= 20 else np.nan)
    return out


def band_fidelity(pred: np.ndarray, ret: np.ndarray) -> list[tuple[int, int]]:
    """Per band of the return's depth, (cells within 25 % of the return, cells) over the cells
    where both are positive; pooled over frames by the caller."""
    ok = (pred > 0) & (ret > 0)
    ratio = np.where(ok, pred / np.where(ok, ret, 1), 1)
    good = np.maximum(ratio, 1 / ratio) < 1.25
    return [
        (int((good & m).sum()), int(m.sum()))
        for m in (ok & (ret > lo) & (ret <= hi) for lo, hi in BANDS)
    ]


def print_fidelity(title: str, logs: dict, counts: dict, unit: str) -> None:
    """One table of rows x BANDS: exp of the median over frames of each frame's median log
    ratio (`band_biases`), and delta1 pooled over the pixels (`band_fidelity` counts)."""
    print(f"{title}: median ratio / delta1")
    print(f"{'':<20}" + "".join(f"{f'{lo}-{hi} m':>15}" for lo, hi in BANDS))
    for row in logs:
        with np.errstate(all="ignore"):
            med = np.exp(np.nanmedian(np.array(logs[row]), axis=0))
        d1 = counts[row][:, 0] / np.maximum(counts[row][:, 1], 1)
        print(f"{row:<20}" + "".join(f"{m:>8.3f} /{d:.2f}" for m, d in zip(med, d1)))
    n = next(iter(counts.values()))[:, 1]  # every row is scored on the same pixels
    print(f"{unit:<20}" + "".join(f"{k:>15d}" for k in n))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="a lead-train model.pt or step_*.pt")
    ap.add_argument("dataset", type=Path, help="a lead-build-dataset folder")
    ap.add_argument("--split", default="test")
    ap.add_argument("--captures", default="s11,s12,s13", help="source captures to score")
    ap.add_argument("--stride", type=int, default=6, help="every k-th frame (near-duplicates)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument(
        "--generator",
        action="store_true",
        help="also the propagations at the returns and outside the input footprint",
    )
    ap.add_argument(
        "--scale",
        choices=("P", "none"),
        default="P",
        help="the outside table's scaling: lead-eval's P (default) or none",
    )
    args = ap.parse_args()
    if args.stride < 1:
        raise SystemExit(f"bench_depth_bias: --stride must be >= 1, got {args.stride}")

    import cv2
    import torch
    from rich.progress import track
    from scored_frames import open_scored

    from model.data import resize_sparse_depth
    from model.inference import predict_network, to_network
    from model.metrics import input_footprint, scale_factor
    from model.ppg import teacher_scale

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model, source = open_scored(
        "bench_depth_bias", args.checkpoint, args.dataset, args.split, args.captures, args.stride
    )
    height, width = model.config.data.height, model.config.data.width
    biases, scales = {r: [] for r in ROWS}, []
    at_ret = {r: [] for r in AT_RETURNS}
    fid = {r: np.zeros((len(BANDS), 2), np.int64) for r in AT_RETURNS}
    outside = {r: [] for r in OUTSIDE}
    out_fid = {r: np.zeros((len(BANDS), 2), np.int64) for r in OUTSIDE}
    p_factors = {r: [] for r in OUTSIDE}
    with torch.no_grad():
        for j in track(range(len(source)), description="frames", transient=True):
            sample = source.sample(j)
            if sample.gt is None:
                continue
            gt = np.nan_to_num(sample.gt.astype(np.float32))
            part = np.nan_to_num(sample.partial_depth.astype(np.float32))
            rgb, part_t = to_network(model, sample.image, sample.partial_depth)
            teacher = model.teacher(rgb, part_t)[0]
            s = float(teacher_scale(teacher, part_t)[0])
            d_t = cv2.resize(teacher[0, 0].float().cpu().numpy(), gt.shape[::-1],
                             interpolation=cv2.INTER_LINEAR)  # fmt: skip
            scales.append(s)
            biases["returns (full res)"].append(band_biases(part, gt))
            pooled = resize_sparse_depth(part, height, width)
            biases["returns (network)"].append(
                band_biases(pooled, cell_median_gt(gt, height, width))
            )
            biases["D_t"].append(band_biases(d_t, gt))
            biases["s D_t"].append(band_biases(s * d_t, gt))
            if args.generator:
                # "stn" draws no dropout mask, so the generator's samples are those of a run
                # without it.
                out = predict_network(model, rgb, part_t, ("mean", "pdc", "stn"), keep=False)
                ret = part_t[0, 0].cpu().numpy()
                nets = {
                    "s D_t": s * teacher[0, 0].float().cpu().numpy(),
                    "STN+PPG": out["mean"][0][0, 0].float().cpu().numpy(),
                    "STN+PPG+PDC": out["pdc"][0][0, 0].float().cpu().numpy(),
                }
                for row, pred in nets.items():
                    at_ret[row].append(band_biases(pred, ret))
                    fid[row] += np.array(band_fidelity(pred, ret))
                gt_out = np.where(input_footprint(part), 0, gt)
                for row, comp in OUTSIDE.items():
                    up = cv2.resize(out[comp][0][0, 0].float().cpu().numpy(), gt.shape[::-1],
                                    interpolation=cv2.INTER_LINEAR)  # fmt: skip
                    p = scale_factor("P", up, gt, part)
                    p_factors[row].append(p)
                    pred = up * p if args.scale == "P" else up
                    outside[row].append(band_biases(pred, gt_out))
                    out_fid[row] += np.array(band_fidelity(pred, gt_out))
    if not scales:
        raise SystemExit("bench_depth_bias: no scored frame has ground truth")
    print(f"{args.checkpoint}: {len(scales)} frames; s median {np.median(scales):.3f}")
    print(f"{'':<20}" + "".join(f"{f'{lo}-{hi} m':>11}" for lo, hi in BANDS))
    for row in ROWS:
        with np.errstate(all="ignore"):
            med = np.exp(np.nanmedian(np.array(biases[row]), axis=0))
        print(f"{row:<20}" + "".join(f"{m:>11.3f}" for m in med))
    if args.generator:
        print_fidelity(
            "at the returns (network cells, by the return's depth)", at_ret, fid, "cells"
        )
        scaled = "P-scaled" if args.scale == "P" else "unscaled"
        print_fidelity(
            f"outside the footprint ({scaled} pixels, by the ground truth's depth)",
            outside,
            out_fid,
            "pixels",
        )
        print(
            "P factor (median over frames): "
            + ", ".join(f"{r} {np.median(v):.3f}" for r, v in p_factors.items())
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
