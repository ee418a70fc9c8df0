"""The camera: ray-cast rendering of the street through the distorted pixel grid.

Each pixel's ray goes through its pixel centre (integer coordinates, OpenCV convention) with the
lens distortion removed (`rig.camera.pixel_rays`), so the images carry exactly the distortion of
the intrinsics written to rig.yaml. Rays have z = 1 in the camera frame, so the hit parameter is
the z-depth of the true depth maps.

Shading: Lambertian albedo from the procedural materials under a sun (with cast shadows) and a
sky/ground ambient; glass adds a Fresnel sky reflection; rays that hit nothing see a sky gradient
(depth 0). Then the sensor: per-frame exposure jitter, vignetting, shot and read noise, sRGB
gamma and 8-bit quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.camera import Intrinsics, pixel_rays
from rig.sim.raycast import Caster, surface_albedo
from rig.sim.scene import Scene

SUN_RGB = np.array([1.0, 0.96, 0.88], np.float32) * 2.6
SKY_ZENITH = np.array([0.22, 0.38, 0.75], np.float32)
SKY_HORIZON = np.array([0.7, 0.76, 0.85], np.float32)
GROUND_BOUNCE = np.array([0.22, 0.2, 0.17], np.float32)
EXPOSURE = 0.42  # linear scale that puts a sunlit 40 % albedo surface near mid-grey


@dataclass(frozen=True)
class CameraRig:
    """The camera's intrinsics and its per-pixel rays (H * W, 3) float32, camera frame, z = 1."""

    intrinsics: Intrinsics
    rays: np.ndarray
    vignette: np.ndarray  # (H * W,) float32 relative illumination

    @staticmethod
    def make(intrinsics: Intrinsics) -> CameraRig:
        rays = pixel_rays(intrinsics).reshape(-1, 3).astype(np.float32)
        r2 = rays[:, 0] ** 2 + rays[:, 1] ** 2
        return CameraRig(intrinsics, rays, (1.0 / (1.0 + r2) ** 2).astype(np.float32))


@dataclass(frozen=True)
class Render:
    """One rendered frame: image (H, W, 3) uint8 sRGB; depth (H, W) float32 z-depth in metres,
    0 where the ray hits nothing; moving (H, W) int16 index of the moving object seen, -1 none."""

    image: np.ndarray
    depth: np.ndarray
    moving: np.ndarray


def sky(dirs_world: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """Sky radiance (N, 3) along world directions: horizon-to-zenith gradient with a sun glow."""
    d = dirs_world / np.linalg.norm(dirs_world, axis=1, keepdims=True)
    up = np.clip(d[:, 2], 0.0, 1.0)[:, None]
    col = SKY_HORIZON + (SKY_ZENITH - SKY_HORIZON) * np.sqrt(up)
    below = d[:, 2] < 0
    col[below] = SKY_HORIZON * 0.9
    glow = np.exp((np.einsum("ij,j->i", d, sun.astype(np.float32)) - 1.0) / 0.004)[:, None]
    return col + glow * SUN_RGB * 0.5


def shade(
    caster: Caster,
    scene: Scene,
    origin: np.ndarray,
    dirs: np.ndarray,
    t_ns: int,
    pixel_angle: float,
    shadows: bool,
):
    """Linear radiance (N, 3), z-depth (N,) and mover index (N,) of rays from one origin."""
    origins = np.broadcast_to(origin.astype(np.float32), dirs.shape)
    hits = caster.cast(origins, dirs, t_ns)
    hit = hits.hit
    t = np.where(hit, hits.t, 0.0).astype(np.float32)
    norm_d = np.linalg.norm(dirs, axis=1)
    footprint = t * norm_d * pixel_angle
    rgb, _, flags = surface_albedo(caster, hits, footprint, scene.markings)
    n = hits.normal
    sun = scene.sun.astype(np.float32)
    lit = np.clip(np.einsum("ij,j->i", n, sun), 0.0, None) * hit
    if shadows:
        cand = np.flatnonzero(lit > 0)
        if cand.size:
            p = origins[cand] + t[cand, None] * dirs[cand] + 0.02 * n[cand]
            occ = caster.occluded(p, np.broadcast_to(sun, p.shape), t_ns)
            lit[cand[occ]] = 0.0
    nz = n[:, 2:3]
    ambient = SKY_ZENITH * 0.9 * (0.5 + 0.5 * nz) + GROUND_BOUNCE * (0.5 - 0.5 * nz)
    radiance = rgb * (lit[:, None] * SUN_RGB + ambient)
    glass = np.flatnonzero(flags & 1)
    if glass.size:
        d = dirs[glass] / norm_d[glass, None]
        cos_i = np.clip(-np.einsum("ij,ij->i", d, n[glass]), 0.0, 1.0)
        fresnel = (0.04 + 0.96 * (1.0 - cos_i) ** 5)[:, None]
        refl = d + 2.0 * cos_i[:, None] * n[glass]
        radiance[glass] += fresnel * sky(refl, scene.sun) * 0.9
    miss = np.flatnonzero(~hit)
    if miss.size:
        radiance[miss] = sky(dirs[miss], scene.sun)
    return radiance, t, hits.mover


def render(
    cam: CameraRig,
    caster: Caster,
    scene: Scene,
    T_world_cam: np.ndarray,
    t_ns: int,
    rng: np.random.Generator,
    *,
    shadows: bool = True,
) -> Render:
    """Render one frame from the camera pose `T_world_cam` at time t_ns (LiDAR clock)."""
    K = cam.intrinsics
    R = T_world_cam[:3, :3].astype(np.float32)
    # einsum, not @: small matrix products through BLAS are slow on a busy machine
    dirs = np.einsum("ij,kj->ik", cam.rays, R)
    radiance, depth, mover = shade(
        caster, scene, T_world_cam[:3, 3], dirs, t_ns, 1.0 / K.fx, shadows
    )
    image = expose(radiance * cam.vignette[:, None], rng).reshape(K.height, K.width, 3)
    return Render(image, depth.reshape(K.height, K.width), mover.reshape(K.height, K.width))


def expose(radiance: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Sensor model: exposure jitter (2 %), shot + read noise, sRGB gamma, 8-bit -> uint8."""
    gain = EXPOSURE * (1.0 + 0.02 * rng.standard_normal())
    v = radiance * np.float32(gain)
    sigma = np.sqrt(np.maximum(v, 0.0) * 0.0015 + 0.0008**2)
    v = v + sigma * rng.standard_normal(v.shape, dtype=np.float32)
    v = np.clip(v, 0.0, 1.0)
    srgb = np.where(v <= 0.0031308, 12.92 * v, 1.055 * np.power(v, 1.0 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)
