"""Z-buffer rate: `dataset.render.zbuffer` next to Open3D's `project_to_depth_image`, same run.

    .venv/bin/python bench/bench_render.py [--points 10000000] [--repeat 5]

Points are spread over a frustum slightly wider than a 1536 x 1024 camera (41.3 x 31.3 degrees,
the paper's FLIR camera) at 1-300 m, so ~85 % land in the image. Open3D runs with depth_scale=1
and a large depth_max (its defaults clip at 3 m). Prints points/s of both and their ratio (by
wall time and by CPU time), that the two depth images agree, and the CPU time of each next to
its wall time (on a shared machine the wall time includes waiting for a core). Also times the
full ground-truth renderer (`dataset.render.render_ground_truth`) on the same points.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dataset.render import render_ground_truth, zbuffer
from rig.camera import Intrinsics


def _points(n: int, intr: Intrinsics, rng: np.random.Generator) -> np.ndarray:
    z = rng.uniform(1.0, 300.0, n)
    u = rng.uniform(-0.05 * intr.width, 1.05 * intr.width, n)
    v = rng.uniform(-0.05 * intr.height, 1.05 * intr.height, n)
    x = (u - intr.cx) / intr.fx * z
    y = (v - intr.cy) / intr.fy * z
    return np.stack([x, y, z], axis=1).astype(np.float32)


_CPU: dict[int, float] = {}  # best CPU seconds of each timed function (by id)


def _best(fn, repeat: int) -> tuple[float, object]:
    """Best wall time of `repeat` runs (and the output); the best CPU time goes to _CPU."""
    best, out = np.inf, None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        best = min(best, time.perf_counter() - t)
        _CPU[id(fn)] = min(_CPU.get(id(fn), np.inf), time.process_time() - c)
    return best, out


def _cpu(fn, n: int) -> str:
    """CPU time and rate of a timed function: differs from the wall figure when the machine is
    shared (wall > CPU) or the function runs threads (CPU > wall)."""
    c = _CPU[id(fn)]
    return f"(CPU {c * 1e3:.1f} ms = {n / c / 1e6:.1f} M points/s)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=10_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    intr = Intrinsics.from_fov(1536, 1024, 41.3, 31.3)
    pts = _points(args.points, intr, np.random.default_rng(0))

    n = args.points

    def ours_fn():
        return zbuffer(intr, pts, z_min=0.01, z_max=1e4)

    t_ours, ours = _best(ours_fn, args.repeat)
    rate_ours = n / t_ours
    print(
        f"dataset.render.zbuffer:   {t_ours * 1e3:8.1f} ms  {rate_ours / 1e6:7.1f} M points/s "
        f"{_cpu(ours_fn, n)}"
    )

    intr_d = Intrinsics(*intr.size, intr.fx, intr.fy, intr.cx, intr.cy, (-0.1, 0.03, 0, 0, 0))

    def dist_fn():
        return zbuffer(intr_d, pts, z_min=0.01, z_max=1e4)

    t_dist, _ = _best(dist_fn, args.repeat)
    print(
        f"  with distortion:        {t_dist * 1e3:8.1f} ms  {n / t_dist / 1e6:7.1f} M points/s "
        f"{_cpu(dist_fn, n)}"
    )

    try:
        import open3d as o3d
    except ImportError:
        print("open3d: not installed, no peer figure")
        return
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts))
    K = o3d.core.Tensor(intr.K)

    # Open3D rounds u to the nearest pixel with centres at integers, like us (checked below).
    def o3d_render():
        img = cloud.project_to_depth_image(
            intr.width, intr.height, K, depth_scale=1.0, depth_max=1e4
        )
        return np.asarray(img.as_tensor().numpy())[..., 0]

    t_o3d, theirs = _best(o3d_render, args.repeat)
    rate_o3d = n / t_o3d
    print(
        f"open3d project_to_depth_image: {t_o3d * 1e3:8.1f} ms  {rate_o3d / 1e6:7.1f} M points/s "
        f"{_cpu(o3d_render, n)}"
    )
    cpu_ratio = _CPU[id(o3d_render)] / _CPU[id(ours_fn)]
    print(
        f"ratio (ours / open3d): {rate_ours / rate_o3d:.2f}x by wall time, {cpu_ratio:.2f}x by CPU"
    )
    both = (ours > 0) & (theirs > 0)
    agree = np.mean(np.abs(ours[both] - theirs[both]) <= 1e-3 * ours[both])
    print(
        f"agreement: {both.sum()} pixels filled by both, {agree * 100:.2f} % equal depth; "
        f"filled only by ours {int(((ours > 0) & (theirs == 0)).sum())}, "
        f"only by open3d {int(((theirs > 0) & (ours == 0)).sum())}"
    )

    spacing = np.float32(300.0 * np.radians(0.02))  # a TLS 0.02 degree grid at 300 m

    def gt_fn():
        return render_ground_truth(intr, pts, spacing)

    t_gt, _ = _best(gt_fn, 1)
    print(
        f"render_ground_truth (splats + visibility + fits): {t_gt:.2f} s "
        f"({args.points / t_gt / 1e6:.1f} M points/s) {_cpu(gt_fn, n)}"
    )


if __name__ == "__main__":
    main()
