"""The metric scale of a trained pose network: its translation between neighbouring frames
against the metres the vehicle drove (the dataset's `travel_m`, from the capture's GNSS speed
over ground), on drive frames of a dataset.

    .venv/bin/python bench/bench_pose_scale.py RUN/model.pt DS [--captures s2,s3] [--max 200]
        [--truth CAPS]

Prints the median and quartiles of |t_pose| / travel over the frame pairs (t-1, t) whose
travel is known and at least --min-travel metres (a standing vehicle has no scale). 1 means
metric translations: the photometric loss then ties the teacher's depth away from the LiDAR's
returns to the metric scale. Without `loss.w_travel` nothing fixes it. With --truth CAPS (a
folder of simulated captures, CAPS/<capture>/truth/trajectory.csv) the simulator's true path
length between the two frames is the reference instead (its peer: how far GNSS `travel_m`
itself is off the truth is printed beside it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("ds", type=Path)
    ap.add_argument("--captures", default=None, help="comma-separated capture names (default all)")
    ap.add_argument("--split", default="train")
    ap.add_argument("--max", type=int, default=200, help="at most this many frames, evenly spaced")
    ap.add_argument("--min-travel", type=float, default=0.05, help="metres")
    ap.add_argument("--truth", type=Path, default=None, help="simulated captures' folder")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    import torch

    from dataset.store import DatasetReader
    from model.inference import load_checkpoint, to_network

    torch.set_num_threads(args.threads)
    model = load_checkpoint(args.checkpoint)
    reader = DatasetReader(args.ds, args.split)
    wanted = None if args.captures is None else set(args.captures.split(","))
    index = [
        i
        for i, r in enumerate(reader.records)
        if r.prev_image
        and r.travel_m is not None
        and r.travel_m[0] is not None
        and r.travel_m[0] >= args.min_travel
        and (wanted is None or r.source.capture in wanted)
    ]
    if not index:
        print("bench_pose_scale: no frame pair with a known travel distance", file=sys.stderr)
        return 1
    index = index[:: max(1, len(index) // args.max)][: args.max]
    ratios, gnss_vs_truth, cache = [], [], {}
    with torch.no_grad():
        for i in index:
            s = reader.sample(i)
            rec = s.record
            cur, _ = to_network(model, s.image, s.partial_depth)
            prev, _ = to_network(model, s.prev_image, s.partial_depth)
            _, t = model.pose(prev, cur)
            ref = rec.travel_m[0]
            if args.truth is not None:
                true = _true_path_m(args.truth, rec.source.capture, rec.source.frame,
                                    Path(rec.prev_image).stem, cache)  # fmt: skip
                gnss_vs_truth.append(ref / true)
                ref = true
            ratios.append(float(t.norm()) / ref)
    r = np.array(ratios)
    what = "the simulator's true path" if args.truth is not None else "GNSS travel_m"
    print(f"{len(r)} frame pairs; |t_pose| / {what}: median {np.median(r):.3f} "
          f"(quartiles {np.percentile(r, 25):.3f} - {np.percentile(r, 75):.3f})")  # fmt: skip
    if gnss_vs_truth:
        g = np.array(gnss_vs_truth)
        print(f"peer: GNSS travel_m / true path: median {np.median(g):.3f} "
              f"(quartiles {np.percentile(g, 25):.3f} - {np.percentile(g, 75):.3f})")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
