"""The z-buffer and the projection to pixels: exactly rig.camera's projection, point by point."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dataset.errors import RenderError
from dataset.render.zbuffer import project_to_pixels, zbuffer
from rig.camera import Intrinsics, project, unproject_pixels
from tests.dataset.render.scene import DIST


def _points_off_boundaries(intr: Intrinsics, n: int, rng) -> np.ndarray:
    """Camera-frame points whose float64 projection is at least 0.01 px from any pixel border,
    some outside the image, at random depths (several per pixel)."""
    pts = []
    while sum(len(p) for p in pts) < n:
        z = rng.uniform(0.5, 50.0, 4 * n)
        xy = rng.uniform(-0.5, 0.5, (4 * n, 2)) * [intr.width / intr.fx, intr.height / intr.fy]
        p = np.column_stack([xy * z[:, None], z])
        uv = project(intr, p).uv
        frac = np.abs((uv + 0.5) - np.round(uv + 0.5))
        pts.append(p[np.all(frac > 0.01, axis=1)].astype(np.float32))
    return np.concatenate(pts)[:n]


def brute_force_zbuffer(intr: Intrinsics, pts: np.ndarray, z_min, z_max) -> np.ndarray:
    """One point at a time, with rig.camera.project (float64) as the projection."""
    depth = np.zeros((intr.height, intr.width), np.float32)
    proj = project(intr, pts.astype(np.float64))
    for (u, v), z in zip(proj.uv, pts[:, 2]):
        if not (np.isfinite(u) and z_min <= z <= z_max):
            continue
        col, row = math.floor(u + 0.5), math.floor(v + 0.5)
        inside = 0 <= col < intr.width and 0 <= row < intr.height
        if inside and (depth[row, col] == 0 or z < depth[row, col]):
            depth[row, col] = z
    return depth


@pytest.mark.parametrize(
    "dist",
    [
        (),
        DIST,
        (-0.1, 0.03, 0.0, 0.0, 0.0),  # zero terms are left out of the evaluation
        (-0.1, 0.0, 0.0, 0.002, 0.0),
        (0.05, -0.02, 0.001, 0.0, 0.01, 0.02, 0.0, 0.003),  # rational model
    ],
)
def test_zbuffer_matches_brute_force_exactly(dist):
    intr = Intrinsics.from_fov(40, 30, 50.0, 40.0, dist)
    rng = np.random.default_rng(1)
    pts = _points_off_boundaries(intr, 3000, rng)
    got = zbuffer(intr, pts, z_min=1.0, z_max=40.0, chunk=257)  # several chunks
    want = brute_force_zbuffer(intr, pts, 1.0, 40.0)
    assert (want > 0).sum() > 0.8 * want.size
    np.testing.assert_array_equal(got, want)


def test_zbuffer_ignores_points_behind_and_beyond_the_distortion_fold():
    intr = Intrinsics.from_fov(64, 48, 60.0, 45.0, (-0.4, 0.0, 0.0, 0.0))
    r_fold = intr.max_normalized_radius
    # One point behind the camera, one far outside the field of view whose polynomial
    # projection folds back into the image, one point in view.
    behind = [0.0, 0.0, -5.0]
    folded = [1.2 * r_fold * 10.0, 0.0, 10.0]
    good = [0.0, 0.0, 7.0]
    depth = zbuffer(intr, np.array([behind, folded, good], np.float32))
    assert (depth > 0).sum() == 1
    assert depth[round(intr.cy), round(intr.cx)] == np.float32(7.0)


def test_zbuffer_plane_at_known_depth_fills_every_pixel():
    intr = Intrinsics.from_fov(80, 60, 40.0, 30.0, DIST)
    uv = np.stack(np.meshgrid(np.arange(-0.45, 80, 0.3), np.arange(-0.45, 60, 0.3)), -1)
    xy = unproject_pixels(intr, uv.reshape(-1, 2))
    pts = np.column_stack([xy * 12.5, np.full(len(xy), 12.5)]).astype(np.float32)
    depth = zbuffer(intr, pts)
    assert np.all(depth == np.float32(12.5))


def test_zbuffer_range_and_shape_errors():
    intr = Intrinsics.from_fov(8, 6, 40.0, 30.0)
    with pytest.raises(RenderError, match="expected points"):
        zbuffer(intr, np.zeros((5, 2)))
    with pytest.raises(RenderError, match="0 < z_min < z_max"):
        zbuffer(intr, np.zeros((5, 3)), z_min=5.0, z_max=1.0)
    assert zbuffer(intr, np.zeros((0, 3))).shape == (6, 8)


def test_project_to_pixels_matches_rig_camera_project():
    intr = Intrinsics.from_fov(120, 90, 50.0, 40.0, DIST)
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-6, 6, (5000, 2)), rng.uniform(1, 20, 5000)])
    pp = project_to_pixels(intr, pts.astype(np.float32))
    ref = project(intr, pts[pp.source].astype(np.float32).astype(np.float64)).uv
    np.testing.assert_allclose(np.column_stack([pp.u, pp.v]), ref, atol=2e-3)
    inside = np.all((ref > -0.5) & (ref < [119.5, 89.5]), axis=1)
    assert inside.all() and len(pp.z) > 1000
    cols, rows = pp.pixel % 120, pp.pixel // 120
    np.testing.assert_array_equal(cols, np.floor(pp.u + 0.5))
    np.testing.assert_array_equal(rows, np.floor(pp.v + 0.5))
