"""The optional tables of bench_lead.py, each on the benchmark's own run and frames: where a
trained model's depth goes wrong, not whether it passes.

- `stage_table` (--stages): per PPG stage, how the propagation moves the scale;
- `depth_bias_table` (--depth-bias): by ground-truth depth band, the bias of the input, of the
  teacher and of each composition outside the input footprint;
- `pose_scale_table` (--pose-scale): the pose network's translation against the metres driven.

Network-size tensors are (1, C, h, w); depths are metres, 0 = none.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

STAGE_COLUMNS = ("ratio/s", "out/sDt crop", "out/sDt new", "out/in old", "out/meas", "within 25%")
BANDS = ((0, 15), (15, 30), (30, 60), (60, 120), (120, 500))  # metres, (lo, hi]
# lead-eval's row -> `model.inference.predict_network`'s output it scores.
OUTSIDE_ROWS = {"MonoDepth2-P": "teacher", "STN": "stn", "STN+PPG": "mean", "STN+PPG+PDC": "pdc"}


def _log_median(x) -> float:
    """exp of the median of log x (an even count takes the geometric mean of the middle pair);
    NaN for no value. x: a torch tensor of positive values."""
    return float(x.log().float().quantile(0.5).exp()) if x.numel() else math.nan


def _nanmedian(values: list[float]) -> float:
    """The median of the values that are not NaN; NaN when none is (a stage without a ring)."""
    kept = [v for v in values if not math.isnan(v)]
    return float(np.median(kept)) if kept else math.nan


def stage_rows(model, rgb, part, composition: str) -> list[dict[str, float]]:
    """One frame -> per stage i the per-frame medians of:

    - ratio/s: Eq. (1)'s ratio over s, the teacher scale from the partial depth
      (`model.ppg.teacher_scale`): 1 where the previous stage kept the partial depth's scale;
    - out/sDt crop, out/sDt new: D_i / (s D_t) over the stage crop and over the pixels with no
      D_{i-1} (the ring new at this stage): the generator's drift from the scaled teacher it is
      trained towards (L_pseudo);
    - out/in old: D_i / D_i^m where D_{i-1} is defined: how much the stage changes its input;
    - out/meas and within 25%: D_i against the measured depth on the returns in the crop,
      before `keep_measured` (with which they would be 1 by construction).

    composition: "pdc" (Eq. 4) or "mean" (the STN+PPG row); the model's own settings otherwise.
    """
    from model.ppg import propagate, teacher_scale

    mc, ext = model.config.model, model.config.extensions.model
    teacher = model.teacher(rgb, part)[0]
    s = float(teacher_scale(teacher, part)[0])
    run = propagate(
        model.generator, rgb, part, teacher, mc.n_stages, mc.n_samples, mc.pdc_lambda,
        composition, ext.keep_measured, ext.generator_return_mask,
    )  # fmt: skip
    rows = []
    for stage, d in zip(run.inputs, run.composed):
        old, meas = stage.previous > 0, stage.partial > 0
        rel = (d / (s * stage.blur))[0, 0]
        err = (d[meas] / stage.partial[meas]).log().abs()
        rows.append(
            {
                "ratio/s": _log_median((stage.scaled / stage.blur).flatten()) / s,
                "out/sDt crop": _log_median(rel.flatten()),
                "out/sDt new": _log_median(rel[~old[0, 0]]),
                "out/in old": _log_median((d / stage.mixed)[old]),
                "out/meas": _log_median(d[meas] / stage.partial[meas]),
                "within 25%": float((err < math.log(1.25)).float().mean()),  # NaN: no return
            }
        )
    return rows


def stage_table(model, source, composition: str, seed: int = 0) -> None:
    """Print the median over `source`'s frames of each stage's `stage_rows`."""
    import torch

    from model.inference import to_network

    frames = []
    with torch.no_grad():
        for j in range(len(source)):
            sample = source.sample(j)
            rgb, part = to_network(model, sample.image, sample.partial_depth)
            torch.manual_seed(seed * 1_000_003 + j)
            frames.append(stage_rows(model, rgb, part, composition))
    mc = model.config.model
    print(
        f"\nPPG stages ({len(frames)} frames, {composition} of {mc.n_samples} samples, "
        f"keep_measured {model.config.extensions.model.keep_measured}; medians over frames):"
    )
    print("  stage " + "".join(f"{c:>14}" for c in STAGE_COLUMNS))
    for i in range(mc.n_stages):
        vals = [_nanmedian([f[i][c] for f in frames]) for c in STAGE_COLUMNS]
        print(f"  {i + 1:5d} " + "".join(f"{v:14.3f}" for v in vals))


def cell_median_gt(gt: np.ndarray, height: int, width: int) -> np.ndarray:
    """(h, w) metres, 0 = invalid -> (height, width): the median of the valid pixels whose
    centre lands in each cell (the cells of `model.data.resize_sparse_depth`), 0 where none."""
    h, w = gt.shape
    v, u = np.nonzero(gt > 0)
    ty = np.minimum(((v + 0.5) * height / h).astype(np.int64), height - 1)
    tx = np.minimum(((u + 0.5) * width / w).astype(np.int64), width - 1)
    cell = ty * width + tx
    order = np.lexsort((gt[v, u], cell))  # by cell, then by depth
    cell, vals = cell[order], gt[v, u][order]
    starts = np.r_[0, np.flatnonzero(np.diff(cell)) + 1]
    counts = np.diff(np.r_[starts, len(cell)])
    lo, hi = vals[starts + (counts - 1) // 2], vals[starts + counts // 2]
    out = np.zeros(height * width, np.float32)
    out[cell[starts]] = (lo + hi) / 2
    return out.reshape(height, width)


def band_biases(pred: np.ndarray, ref: np.ndarray) -> list[float]:
    """Per band of `ref`'s depth, the median log(pred / ref) over the pixels where both are
    positive (NaN: under 20 pixels)."""
    ok = (pred > 0) & (ref > 0)
    out = []
    for lo, hi in BANDS:
        m = ok & (ref > lo) & (ref <= hi)
        out.append(float(np.median(np.log(pred[m] / ref[m]))) if m.sum() >= 20 else math.nan)
    return out


def band_fidelity(pred: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Per band of `ref`'s depth, (pixels within 25 % of ref, pixels) where both are positive:
    (len(BANDS), 2), pooled over frames by the caller."""
    ok = (pred > 0) & (ref > 0)
    ratio = np.where(ok, pred / np.where(ok, ref, 1), 1)
    good = np.maximum(ratio, 1 / ratio) < 1.25
    bands = [ok & (ref > lo) & (ref <= hi) for lo, hi in BANDS]
    return np.array([(int((good & m).sum()), int(m.sum())) for m in bands])


def _print_bands(title: str, logs: dict, counts: dict | None = None) -> None:
    """Rows x BANDS: exp of the median over frames of each frame's median log ratio, with
    delta1 pooled over the pixels when `counts` is given."""
    print(f"\n{title}")
    print(f"  {'':<20}" + "".join(f"{f'{lo}-{hi} m':>15}" for lo, hi in BANDS))
    for row, per_frame in logs.items():
        with np.errstate(all="ignore"):
            med = np.exp(np.nanmedian(np.array(per_frame), axis=0))
        if counts is None:
            print(f"  {row:<20}" + "".join(f"{m:>15.3f}" for m in med))
            continue
        d1 = counts[row][:, 0] / np.maximum(counts[row][:, 1], 1)
        print(f"  {row:<20}" + "".join(f"{m:>8.3f} /{d:.2f}" for m, d in zip(med, d1)))
    if counts is not None:
        n = next(iter(counts.values()))[:, 1]  # every row is scored on the same pixels
        print(f"  {'pixels':<20}" + "".join(f"{k:>15d}" for k in n))


def depth_bias_table(model, source) -> None:
    """Print, by ground-truth depth band, the median ratio to the ground truth over `source`'s
    frames (1 = unbiased, 0.8 = 20 % too near) of: the partial depth at full resolution and at
    the network's cells, the teacher's depth D_t and s D_t (MonoDepth2-P's P scaling); then,
    outside the input footprint, each lead-eval row upsampled and P-scaled as lead-eval scores
    it, with delta1 pooled over the pixels, and the median P factor of each row."""
    import cv2
    import torch

    from model.data import resize_sparse_depth
    from model.inference import predict_network, to_network
    from model.metrics import input_footprint, scale_factor
    from model.ppg import teacher_scale

    height, width = model.config.data.height, model.config.data.width
    inputs: dict[str, list] = {r: [] for r in ("returns", "returns (network)", "D_t", "s D_t")}
    outside: dict[str, list] = {r: [] for r in OUTSIDE_ROWS}
    counts = {r: np.zeros((len(BANDS), 2), np.int64) for r in OUTSIDE_ROWS}
    p_factors: dict[str, list] = {r: [] for r in OUTSIDE_ROWS}
    torch.manual_seed(0)
    with torch.no_grad():
        for j in range(len(source)):
            sample = source.sample(j)
            if sample.gt is None:
                continue
            gt = np.nan_to_num(sample.gt.astype(np.float32))
            part = np.nan_to_num(sample.partial_depth.astype(np.float32))
            rgb, part_t = to_network(model, sample.image, sample.partial_depth)
            out = predict_network(model, rgb, part_t, ("stn", "mean", "pdc"), keep=False)
            up = {
                k: cv2.resize(d[0, 0].float().cpu().numpy(), gt.shape[::-1],
                              interpolation=cv2.INTER_LINEAR)
                for k, (d, _) in out.items()
            }  # fmt: skip
            s = float(teacher_scale(out["teacher"][0], part_t)[0])
            inputs["returns"].append(band_biases(part, gt))
            pooled = resize_sparse_depth(part, height, width)
            inputs["returns (network)"].append(
                band_biases(pooled, cell_median_gt(gt, height, width))
            )
            inputs["D_t"].append(band_biases(up["teacher"], gt))
            inputs["s D_t"].append(band_biases(s * up["teacher"], gt))
            gt_out = np.where(input_footprint(part), 0, gt)
            for row, key in OUTSIDE_ROWS.items():
                p = scale_factor("P", up[key], gt, part)
                p_factors[row].append(p)
                outside[row].append(band_biases(up[key] * p, gt_out))
                counts[row] += band_fidelity(up[key] * p, gt_out)
    n = len(inputs["D_t"])
    if n == 0:
        print("\ndepth bias: no frame has ground truth")
        return
    _print_bands(f"depth bias by ground-truth band ({n} frames; median ratio to GT)", inputs)
    _print_bands("outside the input footprint (P-scaled; median ratio / delta1)", outside, counts)
    print(
        "  P factor (median over frames): "
        + ", ".join(f"{r} {np.median(v):.3f}" for r, v in p_factors.items())
    )


def _true_path_m(caps: Path, capture: str, frame: str, prev_frame: str, cache: dict) -> float:
    """Length of the simulator's trajectory between two camera frames' times, metres."""
    if capture not in cache:
        from rig.capture import load_rig

        traj = np.genfromtxt(caps / capture / "truth" / "trajectory.csv", delimiter=",",
                             skip_header=1)  # fmt: skip
        # camera stamps -> the LiDAR (GNSS) clock of the trajectory
        offset = load_rig(caps / capture / "rig.yaml").camera.time_offset_ns
        rows = (caps / capture / "camera" / "timestamps.csv").read_text().splitlines()[1:]
        stamps = {r.split(",")[0].removesuffix(".png"): int(r.split(",")[1]) - offset for r in rows}
        cache[capture] = (traj, stamps)
    traj, stamps = cache[capture]
    t = np.linspace(stamps[prev_frame], stamps[frame], 11)
    xyz = np.stack([np.interp(t, traj[:, 0], traj[:, k]) for k in (1, 2, 3)], axis=1)
    return float(np.linalg.norm(np.diff(xyz, axis=0), axis=1).sum())


def pose_scale_table(
    model, source, caps: Path, max_pairs: int = 200, min_travel: float = 0.05
) -> None:
    """Print the median and quartiles of |t_pose| / the metres driven over the frame pairs
    (t-1, t) of `source` (a subset of the train split, with records) whose GNSS `travel_m` is
    known and at least `min_travel` (a standing vehicle has no scale), against the simulator's
    true path (`caps`/<capture>/truth), and, as its peer, GNSS travel_m / the true path. 1 means
    metric translations, which tie the teacher's depth away from the returns to metres."""
    import torch

    from model.inference import to_network

    index = [
        i
        for i, r in enumerate(source.records)
        if r.prev_image and r.travel_m and r.travel_m[0] is not None and r.travel_m[0] >= min_travel
    ]
    if not index:
        print("\npose scale: no frame pair with a known travel distance")
        return
    index = index[:: max(1, len(index) // max_pairs)][:max_pairs]
    pose: list[float] = []
    gnss: list[float] = []
    cache: dict[str, tuple] = {}
    with torch.no_grad():
        for i in index:
            s = source.sample(i)
            rec = s.record
            cur, _ = to_network(model, s.image, s.partial_depth)
            prev, _ = to_network(model, s.prev_image, s.partial_depth)
            _, t = model.pose(prev, cur)
            true = _true_path_m(caps, rec.source.capture, rec.source.frame,
                                Path(rec.prev_image).stem, cache)  # fmt: skip
            pose.append(float(t.norm()) / true)
            gnss.append(rec.travel_m[0] / true)

    def quartiles(x: list[float]) -> str:
        q = np.percentile(x, [50, 25, 75])
        return f"median {q[0]:.3f} (quartiles {q[1]:.3f} - {q[2]:.3f})"

    print(f"\npose scale over {len(pose)} frame pairs: |t_pose| / true path {quartiles(pose)}")
    print(f"  peer: GNSS travel_m / true path {quartiles(gnss)}")
