"""Occlusion removal and the partial depth: far points leaking between near ones are dropped."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.errors import RenderError
from dataset.render.partial import PartialDepthConfig, remove_occluded, render_partial_depth
from dataset.render.zbuffer import zbuffer
from rig.camera import Intrinsics, project
from rig.geometry import T_cam_lidar_nominal, transform_points


def test_remove_occluded_drops_far_points_between_near_ones():
    depth = np.zeros((20, 20), np.float32)
    depth[5:15:2, 5:15:2] = 10.0  # a sparse near object
    depth[6, 6] = depth[8, 9] = 30.0  # background leaking between its points
    depth[18, 2] = 30.0  # background far from it
    out = remove_occluded(depth, kernel=5, rel_threshold=0.1)
    assert out[6, 6] == 0 and out[8, 9] == 0
    assert out[18, 2] == 30.0
    np.testing.assert_array_equal(out[5:15:2, 5:15:2], 10.0)
    with pytest.raises(RenderError, match="odd"):
        remove_occluded(depth, kernel=4)


def test_partial_depth_removes_parallax_leaks():
    intr = Intrinsics.from_fov(160, 120, 40.0, 30.0)
    T_cam_lidar = T_cam_lidar_nominal.copy()
    T_cam_lidar[:3, 3] = [0.0, 0.4, 0.0]  # the LiDAR sits 40 cm above the camera
    rng = np.random.default_rng(5)
    # Lidar frame (x forward): a sparse near panel at 8 m and a dense wall at 40 m behind it.
    g = np.arange(-1.0, 1.0, 0.125)  # a jittered grid: ~3.4 px between points
    Y, Z = np.meshgrid(g, g)
    yz = np.column_stack([Y.ravel(), Z.ravel()]) + rng.uniform(-0.02, 0.02, (Y.size, 2))
    near = np.column_stack([np.full(Y.size, 8.0), yz])
    far = np.column_stack(
        [np.full(20000, 40.0), rng.uniform(-10, 10, 20000), rng.uniform(-7, 7, 20000)]
    )
    pts = np.concatenate([near, far])
    raw = zbuffer(intr, transform_points(T_cam_lidar, pts.astype(np.float32)))
    got = render_partial_depth(intr, pts, T_cam_lidar, PartialDepthConfig(visibility_kernel=7))
    panel = np.zeros_like(raw, dtype=bool)
    proj = project(intr, transform_points(T_cam_lidar, near)).uv
    lo, hi = np.floor(proj.min(0)).astype(int) + 2, np.ceil(proj.max(0)).astype(int) - 2
    panel[lo[1] : hi[1], lo[0] : hi[0]] = True
    assert np.sum(panel & (raw > 20)) > 20  # the raw projection does leak ...
    assert np.sum(panel & (got > 20)) == 0  # ... the partial depth does not
    assert np.sum(panel & (got > 0)) > 100
    assert np.sum(~panel & (got > 30)) > 0.5 * np.sum(~panel & (raw > 30))
