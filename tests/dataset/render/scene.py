"""An analytic scene for the render tests: boxes on a ground plane, ray-cast exactly; a camera
looking down the street and a scanner standing beside it."""

from __future__ import annotations

import numpy as np

from rig.camera import Intrinsics, pixel_rays
from rig.geometry import T_cam_lidar_nominal, invert, make_T, transform_points

DIST = (-0.12, 0.05, 0.001, -0.0005, 0.0)


def ray_cast(origin, dirs, boxes, ground=True) -> np.ndarray:
    """Nearest hit distance (along `dirs`, any length) from `origin` (3,) to axis-aligned boxes
    [(lo, hi)] and the ground z = 0; inf where nothing is hit. World frame, z up."""
    origin = np.asarray(origin, dtype=np.float64)
    best = np.full(dirs.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        for lo, hi in boxes:
            t1, t2 = (np.asarray(lo) - origin) * inv, (np.asarray(hi) - origin) * inv
            t_in = np.nanmax(np.minimum(t1, t2), axis=1)
            t_out = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (t_in <= t_out) & (t_in > 1e-9) & (t_in < best)
            best = np.where(hit, t_in, best)
        if ground:
            tg = -origin[2] / dirs[:, 2]
            best = np.where((tg > 1e-9) & (tg < best), tg, best)
    return best


SCENE = [
    ((20, -3, 0), (22, 3, 4)),  # a wall 20 m ahead
    ((21, 4, 0), (21.5, 4.6, 3)),  # a thin post
    ((35, 6, 0), (37, 12, 6)),
    ((60, -20, 0), (62, 20, 15)),  # a building behind
    ((120, -60, 0), (125, 60, 40)),
]
# The camera looks along world +x from 1.5 m up; the scanner stands 1.8 m to its side.
T_WORLD_CAM = make_T(T_cam_lidar_nominal[:3, :3].T, [0.0, 0.0, 1.5])
STATION = np.array([1.0, 1.8, 1.8])


def true_depth(intr: Intrinsics, boxes=SCENE) -> np.ndarray:
    """Exact z-depth (H, W) of the scene through every pixel centre (0 = sky)."""
    rays = pixel_rays(intr).reshape(-1, 3)  # z = 1: the hit distance is the z-depth
    t = ray_cast(T_WORLD_CAM[:3, 3], rays @ T_WORLD_CAM[:3, :3].T, boxes)
    return np.where(np.isfinite(t), t, 0.0).reshape(intr.height, intr.width).astype(np.float32)


def tls_scan(step_deg: float, boxes=SCENE, noise_m=0.0, seed=0) -> np.ndarray:
    """A scan from STATION on a regular azimuth x elevation grid: points (N, 3) in the
    scanner frame (world axes, origin at the scanner)."""
    az = np.radians(np.arange(-60.0, 60.0, step_deg))
    el = np.radians(np.arange(-40.0, 40.0, step_deg))
    A, E = np.meshgrid(az, el)
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    t = ray_cast(STATION, d, boxes)
    ok = np.isfinite(t)
    t = t[ok] + np.random.default_rng(seed).normal(0.0, noise_m, ok.sum()) if noise_m else t[ok]
    return d[ok] * t[:, None]


def scan_in_camera(points_tls: np.ndarray) -> np.ndarray:
    return transform_points(invert(T_WORLD_CAM), points_tls + STATION).astype(np.float32)
