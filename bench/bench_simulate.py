"""Simulation throughput per stage, and bare Open3D ray casting of the same rays as the peer.

Run by hand against the installed package:

    .venv/bin/python bench/bench_simulate.py [--preset demo] [--seed 0] [--keep DIR]

Runs `rig.sim.simulate` for a preset and prints, per stage, what it made per wall-clock second:
camera frames/s (rendered, shaded, with true depth of the station frames, PNG-encoded), Tele-15
points/s (ray cast at each point's own pose, measured, packed, written to pcap and LVX) and TLS
points/s (panorama cast, measured, written to LAS and PLY). The peer is Open3D's RaycastingScene
alone on the same street: a depth image from `create_rays_pinhole` at the camera's size, one
second of Tele-15 beams and a TLS panorama block, cast bare (no shading, noise or files); the
ratio says how much of each stage the ray casting is. Each stage's CPU time (every thread) is
printed beside its wall time. Timing on a shared machine is noisy: the load average at the
start is printed with the figures.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c

from rig.sim import build_world, get_preset, simulate
from rig.sim.presets import rng_for
from rig.sim.simulator import camera_intrinsics
from rig.sim.tele15 import POINT_INTERVAL_NS, Tele15Model, lidar_poses
from rig.sim.vz2000 import scan_grid


def _best(fn, repeat: int) -> tuple[float, float]:
    """(wall s, CPU s) of the fastest of `repeat` calls."""
    best = (np.inf, np.inf)
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        best = min(best, (time.perf_counter() - t, time.process_time() - c))
    return best


def _peer(preset_name: str, seed: int, repeat: int) -> dict[str, tuple[float, float]]:
    """Bare RaycastingScene rates on the preset's street (static parts only): stage ->
    (items per wall second, items per CPU second)."""
    p = get_preset(preset_name)
    w = build_world(p, seed)
    scene = o3d.t.geometry.RaycastingScene()
    for part in w.scene.parts:
        scene.add_triangles(o3c.Tensor(part.vertices), o3c.Tensor(part.faces.astype(np.uint32)))
    t = w.traj.stops[0].start_ns
    k = camera_intrinsics(rng_for(seed, "rig", 1), p.image_scale)
    T_world_cam = w.traj.T_world_vehicle(t) @ w.T_vehicle_cam
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3c.Tensor(k.K), o3c.Tensor(np.linalg.inv(T_world_cam)), k.width, k.height
    )
    scene.cast_rays(rays)  # builds the BVH
    frame_s = _best(lambda: scene.cast_rays(rays), repeat)
    n = 240_000
    t_pts = t + POINT_INTERVAL_NS * np.arange(n, dtype=np.int64)
    d = Tele15Model().directions(100.0 + np.arange(n) * POINT_INTERVAL_NS * 1e-9, np.arange(n) % 6)
    R, o = lidar_poses(w.traj, w.T_vehicle_lidar, t_pts)
    beams = np.concatenate([o, np.einsum("nij,nj->ni", R, d)], axis=1).astype(np.float32)
    lidar_s = _best(lambda: scene.cast_rays(o3c.Tensor(beams)), repeat)
    az, el = scan_grid(p.tls_step_deg)
    a, e = np.meshgrid(np.radians(az[:240]), np.radians(el), indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    origin = np.broadcast_to(T_world_cam[:3, 3] + [0.0, 4.0, 0.0], dirs.shape)
    tls = o3c.Tensor(np.concatenate([origin, dirs], axis=1).astype(np.float32))
    tls_s = _best(lambda: scene.cast_rays(tls), repeat)
    return {
        "camera": (1.0 / frame_s[0], 1.0 / frame_s[1]),
        "lidar": (n / lidar_s[0], n / lidar_s[1]),
        "tls": (len(dirs) / tls_s[0], len(dirs) / tls_s[1]),
        "pixels": (k.width * k.height, k.width * k.height),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="demo", choices=("tiny", "demo", "full"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=5, help="peer timing: best of N")
    ap.add_argument("--keep", metavar="DIR", help="simulate into DIR and keep it")
    args = ap.parse_args()
    load = os.getloadavg()
    print(
        f"machine: {os.cpu_count()} cores, load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.keep) if args.keep else Path(tmp) / "capture"
        t0 = time.perf_counter()
        result = simulate(out, args.preset, args.seed, force=bool(args.keep))
        wall = time.perf_counter() - t0
        size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    cpu = time.process_time()
    peer = _peer(args.preset, args.seed, args.repeat)
    print(f"lead-simulate --preset {args.preset} --seed {args.seed}: {wall:.1f} s wall, "
          f"{cpu:.1f} s CPU (this process), {size / 1e6:.0f} MB written")  # fmt: skip
    print(f"{'stage':<8} {'items':>12} {'unit':<10} {'wall s':>8} {'CPU s':>8} {'rate/s':>12} "
          f"{'peer/s':>12} {'ours/peer':>9} {'CPU ratio':>9}")  # fmt: skip
    for s in result.stages:
        ref = peer.get(s.name)
        # the peer casts rays: compare the TLS stage per ray too (sky rays give no point)
        items = result.counts["tls_rays"] if s.name == "tls" else s.items
        extra = ""
        if ref:
            per_cpu = items / s.cpu_seconds if s.cpu_seconds > 0 else float("inf")
            extra = f"{ref[0]:12,.1f} {items / s.seconds / ref[0]:9.3f} {per_cpu / ref[1]:9.3f}"
        print(f"{s.name:<8} {s.items:12,} {s.unit:<10} {s.seconds:8.2f} {s.cpu_seconds:8.2f} "
              f"{s.rate:12,.1f} {extra}")  # fmt: skip
    print(f"tls rays/s (ours): {result.counts['tls_rays'] / result.stage('tls').seconds:,.0f}")
    print(
        f"peer = Open3D RaycastingScene.cast_rays alone (best of {args.repeat}): camera "
        f"{peer['pixels'][0]:,.0f}-pixel depth images from create_rays_pinhole, 240,000 Tele-15 beams, "
        "a 240-column TLS block"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
