"""Dataset build rate with 1 and 2 workers on a simulated capture, and the ground truth's
figures against the simulator's true depth (same run).

    .venv/bin/python bench/bench_build.py [--preset tiny] [--seed 7] [--capture DIR] [--keep DIR]

Simulates a capture of a held-out seed (or takes --capture), builds the dataset twice from
scratch (1 worker, then 2 workers of the process pool), prints samples/s of each and the ratio,
then scores every test sample's ground truth against truth/depth (mean relative error, share of
leaks off by > 5 %, coverage within 300 m; targets < 0.5 %, <= 0.5 %, >= 70 %).

Calibration: CAPTURE/calibration.yaml when present (lead-calibrate's output); otherwise the
simulator's exact poses from truth/truth.yaml, which then scores the renderer alone (the line
says which). The build keeps the camera's distortion (undistort: false) so that the maps line
up with truth/depth pixel for pixel.
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dataset import store
from dataset.build import (
    CALIBRATION_FILE,
    BuildConfig,
    CaptureCalibration,
    StationCalibration,
    build_dataset,
)
from dataset.render import score_ground_truth


def truth_calibration(capture: Path) -> CaptureCalibration:
    import yaml

    from rig.capture import open_capture

    truth = yaml.safe_load((capture / "truth" / "truth.yaml").read_text())
    stations = {
        s["name"]: StationCalibration(s["name"], np.array(s["T_lidar_tls"]), True, "truth")
        for s in truth["stations"]
    }
    return CaptureCalibration(
        open_capture(capture).intrinsics, np.array(truth["T_cam_lidar"]), stations
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--capture", help="an existing simulated capture instead of simulating one")
    ap.add_argument("--keep", help="keep the datasets under this folder")
    args = ap.parse_args()
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_build_"))
    work.mkdir(parents=True, exist_ok=True)
    if args.capture:
        capture = Path(args.capture)
    else:
        from rig.sim import simulate

        capture = work / f"sim_{args.preset}_{args.seed}"
        t = time.perf_counter()
        simulate(capture, args.preset, args.seed, force=True)
        print(f"simulated {args.preset} seed {args.seed} in {time.perf_counter() - t:.1f} s")
    has_file = (capture / CALIBRATION_FILE).is_file()
    calibrations = None if has_file else {str(capture): truth_calibration(capture)}
    print(f"calibration: {'calibration.yaml' if has_file else 'truth.yaml (exact poses)'}")

    rates = {}
    for workers in (1, 2):
        out = work / f"ds_{workers}w"
        shutil.rmtree(out, ignore_errors=True)
        cfg = BuildConfig(workers=workers, undistort=False)
        s = build_dataset(out, captures=[str(capture)], cfg=cfg, calibrations=calibrations)
        rates[workers] = s.samples_per_s
        print(
            f"{workers} worker(s): {s.built} samples ({s.splits}) in {s.seconds:.1f} s = "
            f"{s.samples_per_s:.2f} samples/s, {s.failed} failed"
        )
    print(f"scaling 2 workers / 1 worker: {rates[2] / rates[1]:.2f}x")

    reader = store.DatasetReader(work / "ds_2w", "test")
    gts, truths = [], []
    for r in reader.records:
        gts.append(store.read_depth(reader.root / r.gt))
        truths.append(np.load(capture / "truth" / "depth" / f"{r.source.frame}.npy"))
    if not gts:
        print("no test samples: no ground-truth figures")
        return
    score = score_ground_truth(np.concatenate(gts), np.concatenate(truths))
    print(
        f"ground truth vs true depth over {len(gts)} test frames: mean relative error "
        f"{score.mean_rel_error * 100:.3f} % (target < 0.5 %), leaks > 5 %: "
        f"{score.leak_fraction * 100:.3f} % (<= 0.5 %), coverage within 300 m: "
        f"{score.coverage * 100:.1f} % (>= 70 %) -> {'PASS' if score.passes() else 'FAIL'}"
    )
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
