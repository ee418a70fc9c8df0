"""The z-buffer and the projection of points to pixels, on `rig.camera`'s one projection.

Depth maps are (H, W) z-depth in metres along the camera's optical axis, 0 = no depth. Points
are in the camera frame of `rig.geometry` (x right, y down, z forward); pixels follow
`rig.camera` (OpenCV: pixel centres at integer coordinates, so a point lands in the pixel
`floor(u + 0.5), floor(v + 0.5)`). Float32 points are projected in float32 (TLS scans hold
tens of millions of points), anything else in float64; the depth map has the points' dtype.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from dataset.errors import RenderError
from rig.camera import Intrinsics, pixel_coordinates

MAX_RANGE_M = 2500.0  # the Riegl VZ-2000's reach: no KITTI-style 80 m clipping anywhere
DEFAULT_CHUNK = 1 << 18  # points per chunk: keeps the temporaries in cache


def as_points(points: np.ndarray, what: str) -> np.ndarray:
    """Points (N, 3), float32 kept as they are, anything else as float64; RenderError naming
    `what` for another shape."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise RenderError(f"{what}: expected points (N, 3), got shape {points.shape}")
    return points.astype(np.float32 if points.dtype == np.float32 else np.float64, copy=False)


def check_range(z_min: float, z_max: float) -> None:
    """RenderError unless 0 < z_min < z_max (z_max may be inf)."""
    if not (math.isfinite(z_min) and 0.0 < z_min < z_max):
        raise RenderError(f"depth range must satisfy 0 < z_min < z_max, got [{z_min}, {z_max}]")


def _columns_rows(
    intrinsics: Intrinsics, u1: np.ndarray, v1: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixel column and row (n,) int32 `floor(u + 0.5)`, `floor(v + 0.5)` of coordinates
    shifted by 1.5, with `width` (column) or `height` (row) for points outside the image.

    floor(u + 0.5) is the truncation of u + 1.5 minus 1 wherever u + 1.5 >= 0; below that (and
    for NaN, inf and values past int32, which the cast turns into INT_MIN, or INT_MAX on some
    CPUs) the result is negative or huge, i.e. out of range as an unsigned number, and the
    unsigned minimum folds every out-of-range value onto the spare index. No branches."""
    with np.errstate(invalid="ignore"):
        ui = u1.astype(np.int32)
        vi = v1.astype(np.int32)
    ui -= 1
    vi -= 1
    uu, vv = ui.view(np.uint32), vi.view(np.uint32)
    np.minimum(uu, intrinsics.width, out=uu)
    np.minimum(vv, intrinsics.height, out=vv)
    return ui, vi


@dataclass(frozen=True)
class _Chunk:
    """The projection of a chunk of points: `start`, the index of its first point; u1, v1 (n,)
    pixel coordinates shifted by 1.5; z (n,); col, row (n,) int32 (`_columns_rows`)."""

    start: int
    u1: np.ndarray
    v1: np.ndarray
    z: np.ndarray
    col: np.ndarray
    row: np.ndarray


def _chunks(
    intrinsics: Intrinsics, pts: np.ndarray, z_min: float, z_max: float, chunk: int
) -> Iterator[_Chunk]:
    """The points projected `chunk` at a time (the temporaries stay in cache). A point outside
    [z_min, z_max] or outside the distortion model's valid radius gets the spare column."""
    step = max(int(chunk), 1)
    for s in range(0, pts.shape[0], step):
        u1, v1, z = pixel_coordinates(
            intrinsics, pts[s : s + step], z_min=z_min, z_max=z_max, shift=1.5
        )
        col, row = _columns_rows(intrinsics, u1, v1)
        yield _Chunk(s, u1, v1, z, col, row)


def zbuffer(
    intrinsics: Intrinsics,
    points_cam: np.ndarray,
    *,
    z_min: float = 0.1,
    z_max: float = MAX_RANGE_M,
    chunk: int = DEFAULT_CHUNK,
) -> np.ndarray:
    """Nearest-wins depth image of points.

    points_cam: (N, 3) metres, camera frame (float32, or float64 for anything else).
    Returns (H, W) z-depth in the points' dtype, metres, 0 where no point lands. Points outside
    [z_min, z_max] or outside the image are ignored. Vectorised: per chunk one projection and
    one `np.minimum.at` into a flat buffer with a spare row and column, where the points
    outside go (no compaction or select pass, which costs more than the scatter on random
    masks).
    """
    check_range(z_min, z_max)
    pts = as_points(points_cam, "zbuffer")
    w1, h1 = intrinsics.width + 1, intrinsics.height + 1
    buf = np.full(w1 * h1, np.inf, dtype=pts.dtype)
    for c in _chunks(intrinsics, pts, z_min, z_max, chunk):
        index = c.row
        index *= w1
        index += c.col
        np.minimum.at(buf, index, c.z)
    depth = np.ascontiguousarray(buf.reshape(h1, w1)[: intrinsics.height, : intrinsics.width])
    depth[depth == np.inf] = 0.0
    return depth


@dataclass(frozen=True)
class PixelPoints:
    """The points of a cloud that land in the image.

    u, v: (M,) pixel coordinates; z: (M,) metres (the points' dtype); pixel: (M,) int32 flat
    index (row * width + column); source: (M,) int64 index of each point in the input cloud,
    increasing.
    """

    u: np.ndarray
    v: np.ndarray
    z: np.ndarray
    pixel: np.ndarray
    source: np.ndarray


def project_to_pixels(
    intrinsics: Intrinsics,
    points_cam: np.ndarray,
    *,
    z_min: float = 0.1,
    z_max: float = MAX_RANGE_M,
    chunk: int = DEFAULT_CHUNK,
) -> PixelPoints:
    """Project points (N, 3) (metres, camera frame; float32, or float64 for anything else) and
    keep those inside the image and the depth range, with their pixel coordinates and flat
    pixel index."""
    check_range(z_min, z_max)
    pts = as_points(points_cam, "project_to_pixels")
    parts = []
    shift = pts.dtype.type(1.5)
    for c in _chunks(intrinsics, pts, z_min, z_max, chunk):
        inside = c.col != intrinsics.width
        inside &= c.row != intrinsics.height
        keep = np.flatnonzero(inside)
        row, col = c.row[keep], c.col[keep]
        row *= intrinsics.width
        row += col
        parts.append((c.u1[keep] - shift, c.v1[keep] - shift, c.z[keep], row, keep + c.start))
    if not parts:
        empty = np.zeros(0, pts.dtype)
        return PixelPoints(empty, empty, empty, np.zeros(0, np.int32), np.zeros(0, np.int64))
    u, v, z, pixel, source = (np.concatenate(c) for c in zip(*parts, strict=True))
    return PixelPoints(u, v, z, pixel, source.astype(np.int64))


def min_image(pixel: np.ndarray, z: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Per-pixel minimum of z at flat pixel indices (inf where no point), (H, W) in z's dtype."""
    buf = np.full(shape[0] * shape[1], np.inf, dtype=z.dtype)
    np.minimum.at(buf, pixel, z)
    return buf.reshape(shape)
