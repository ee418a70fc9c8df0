"""Synthetic scenes for the registration tests: boxes ray-cast by Open3D, no files, no randomness
beyond the seed. A street (ground, two facades with relief, an end building, cars, poles, far
structures), a flat wall, and the sensors that see them: a terrestrial scanner (a spherical grid
of rays, 5 mm range noise) and a Tele-15-sized MEMS cone (random directions, as its
non-repetitive pattern accumulated over a static window; 2 cm range noise).

World frame: x along the street, y left, z up; metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from rig.geometry import invert, make_T, rotation_from_rpy, transform_points

TELE15_FOV_DEG = (14.5, 16.2)  # horizontal, vertical


def _box(center, size, yaw_deg: float = 0.0) -> o3d.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(-np.asarray(size, dtype=np.float64) / 2)
    mesh.rotate(rotation_from_rpy(0.0, 0.0, np.radians(yaw_deg)), center=(0, 0, 0))
    mesh.translate(np.asarray(center, dtype=np.float64))
    return mesh


def _scene(meshes: list[o3d.geometry.TriangleMesh]) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    for mesh in meshes:
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return scene


def street_meshes(seed: int = 0) -> list[o3d.geometry.TriangleMesh]:
    """A 150 m street with structure at every range of a forward-looking cone."""
    rng = np.random.default_rng(seed)
    meshes = [_box((65, 0, -0.25), (190, 80, 0.5))]  # ground, top face at z = 0
    for side in (-1, 1):
        meshes.append(_box((65, side * 13, 8), (150, 2, 16)))  # facade at |y| = 12
        for x in np.arange(-5, 130, 7.0):  # balconies and pillars: relief along the street
            depth = rng.uniform(0.4, 1.4)
            z = rng.uniform(2.0, 12.0)
            meshes.append(
                _box((x + rng.uniform(-1, 1), side * (12 - depth / 2), z), (2.5, depth, 0.3))
            )
            meshes.append(_box((x + 3.5, side * (12 - 0.3), 8), (0.6, 0.6, 16)))
    meshes.append(_box((141, 0, 12), (2, 28, 24)))  # the building closing the street
    for y in np.arange(-10, 11, 4.0):
        meshes.append(_box((139.5, y, rng.uniform(3, 20)), (1.0, 2.0, rng.uniform(1.5, 4))))
    for _ in range(14):  # parked cars and kiosks
        x, y = rng.uniform(8, 125), rng.choice([-1, 1]) * rng.uniform(4, 9)
        meshes.append(_box((x, y, 0.8), (4.5, 1.8, 1.6), rng.uniform(-20, 20)))
    for _ in range(12):  # poles
        x, y = rng.uniform(6, 125), rng.choice([-1, 1]) * rng.uniform(2.5, 10)
        meshes.append(_box((x, y, 3.5), (0.25, 0.25, 7.0)))
    for k in range(6):  # far structures seen above the end building
        meshes.append(_box((300 + 60 * k, rng.uniform(-40, 40), 30), (10, 15, rng.uniform(40, 90))))
    return meshes


def wall_meshes() -> list[o3d.geometry.TriangleMesh]:
    """One flat wall, 40 m ahead, filling the whole cone: a degenerate scene."""
    return [_box((40, 0, 0), (0.5, 200, 200))]


@dataclass(frozen=True)
class Station:
    """What a station sees. mems: (N, 3) lidar frame; tls: (M, 3) tls frame; metres."""

    mems: np.ndarray
    tls: np.ndarray
    T_lidar_tls: np.ndarray  # the truth


def _cast(scene, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    rays = np.hstack([origins, dirs]).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    return t


def tls_scan(scene, T_world_tls, *, step_deg=0.1, azimuth_deg=(-70, 70), elevation_deg=(-35, 50),
             noise_m=0.005, rng=None) -> np.ndarray:  # fmt: skip
    """Spherical grid of rays from the scanner; hits with range noise, in the tls frame."""
    rng = rng or np.random.default_rng(1)
    az = np.radians(np.arange(*azimuth_deg, step_deg))
    el = np.radians(np.arange(*elevation_deg, step_deg))
    A, E = np.meshgrid(az, el)
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    d_world = d @ T_world_tls[:3, :3].T
    t = _cast(scene, np.broadcast_to(T_world_tls[:3, 3], d.shape), d_world)
    hit = np.isfinite(t) & (t < 2000)
    r = t[hit] + rng.normal(0, noise_m, hit.sum())
    return d[hit] * r[:, None]


def mems_cone(scene, T_world_lidar, *, n=60_000, noise_m=0.02, max_range=500.0, rng=None):
    """Random directions in the Tele-15 cone (x forward); hits with range noise, lidar frame."""
    rng = rng or np.random.default_rng(2)
    half = np.radians(np.asarray(TELE15_FOV_DEG) / 2)
    u = np.tan(rng.uniform(-half[0], half[0], n))
    v = np.tan(rng.uniform(-half[1], half[1], n))
    d = np.stack([np.ones(n), u, v], 1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = _cast(scene, np.broadcast_to(T_world_lidar[:3, 3], d.shape), d @ T_world_lidar[:3, :3].T)
    hit = np.isfinite(t) & (t < max_range) & (t > 1.0)
    r = t[hit] + rng.normal(0, noise_m, hit.sum())
    return d[hit] * r[:, None]


def street_station(seed: int = 0, *, n_mems=60_000, tls_step_deg=0.1) -> Station:
    """The MEMS looking down the street (slightly left), the TLS a few metres aside."""
    scene = _scene(street_meshes(seed))
    T_world_lidar = make_T(
        rotation_from_rpy(0.0, np.radians(3.0), np.radians(6.0)), [0.0, 0.5, 1.9]
    )
    T_world_tls = make_T(rotation_from_rpy(0.01, -0.02, np.radians(35.0)), [4.0, -3.5, 2.1])
    rng = np.random.default_rng(seed + 100)
    mems = mems_cone(scene, T_world_lidar, n=n_mems, rng=rng)
    tls = tls_scan(scene, T_world_tls, step_deg=tls_step_deg, azimuth_deg=(-80, 40), rng=rng)
    return Station(mems, tls, invert(T_world_lidar) @ T_world_tls)


def wall_station() -> Station:
    scene = _scene(wall_meshes())
    T_world_lidar = make_T(np.eye(3), [0.0, 0.0, 1.5])
    T_world_tls = make_T(rotation_from_rpy(0.0, 0.0, np.radians(20.0)), [3.0, -2.0, 1.8])
    rng = np.random.default_rng(7)
    mems = mems_cone(scene, T_world_lidar, n=20_000, rng=rng)
    tls = tls_scan(scene, T_world_tls, step_deg=0.2, azimuth_deg=(-60, 40), rng=rng)
    return Station(mems, tls, invert(T_world_lidar) @ T_world_tls)


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return transform_points(T, points)
