"""The TLS ground truth on analytic scenes: exact between points on slanted ground, no leaks
through a sparse foreground, the targets met on a street of boxes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dataset.errors import RenderError
from dataset.render.ground_truth import render_ground_truth
from dataset.render.scan import estimate_angular_step, tls_point_spacing
from dataset.render.score import score_ground_truth
from dataset.render.zbuffer import zbuffer
from rig.camera import Intrinsics, project
from tests.dataset.render.scene import DIST, scan_in_camera, tls_scan, true_depth


def test_estimate_angular_step_of_a_regular_grid():
    pts = tls_scan(0.1)
    assert estimate_angular_step(pts) == pytest.approx(math.radians(0.1), rel=0.06)
    spacing = tls_point_spacing(pts, math.radians(0.1))
    np.testing.assert_allclose(spacing, np.linalg.norm(pts, axis=1) * math.radians(0.1), rtol=1e-6)
    with pytest.raises(RenderError, match="angular step"):
        tls_point_spacing(pts, 0.0)


def test_ground_truth_of_a_slanted_plane_is_exact_between_points():
    intr = Intrinsics.from_fov(96, 64, 40.0, 30.0, DIST)
    # The ground plane seen from 1.5 m: depth changes by several % per pixel row.
    truth = true_depth(intr, boxes=[])
    pts_tls = tls_scan(0.08, boxes=[])
    pts = scan_in_camera(pts_tls)
    gt = render_ground_truth(intr, pts, tls_point_spacing(pts_tls, math.radians(0.08))).depth
    score = score_ground_truth(gt, truth)
    assert score.mean_rel_error < 1e-4 and score.leak_fraction == 0
    assert score.coverage > 0.9
    nearest = zbuffer(intr, pts)  # plain nearest-point depth is visibly worse on slanted ground
    assert score_ground_truth(nearest, truth).mean_rel_error > 10 * score.mean_rel_error


def test_splats_stop_background_leaking_through_a_sparse_foreground():
    intr = Intrinsics.from_fov(128, 96, 40.0, 30.0)
    rng = np.random.default_rng(7)
    # Camera frame: a near plane at 10 m sampled on a 10 cm grid with jitter (gaps between
    # points of ~1.9 px), a dense far plane at 30 m behind, seen from the camera.
    g = np.arange(-1.5, 1.5, 0.1)
    X, Y = np.meshgrid(g, g)
    near = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, 10.0)])
    near[:, :2] += rng.uniform(-0.02, 0.02, (X.size, 2))
    far = np.column_stack(
        [rng.uniform(-12, 12, 600_000), rng.uniform(-9, 9, 600_000), np.full(600_000, 30.0)]
    )
    pts = np.concatenate([near, far]).astype(np.float32)
    spacing = np.concatenate([np.full(len(near), 0.1), np.full(len(far), 0.02)])
    truth = np.full((96, 128), 30.0, np.float32)
    uv = project(intr, near).uv
    c0, r0 = np.ceil(uv.min(0)).astype(int)
    c1, r1 = np.floor(uv.max(0)).astype(int)
    truth[r0 : r1 + 1, c0 : c1 + 1] = 10.0
    panel = truth == 10.0
    raw = zbuffer(intr, pts)
    assert np.sum(panel & (raw > 20)) > 0.2 * panel.sum()  # the plain z-buffer leaks badly
    gt = render_ground_truth(intr, pts, spacing).depth
    assert np.sum(panel & (gt > 20)) == 0
    score = score_ground_truth(gt, truth)
    assert score.leak_fraction == 0 and score.mean_rel_error < 1e-4
    assert np.mean(gt[panel] > 0) > 0.8


@pytest.mark.parametrize("dist", [(), DIST])
def test_ground_truth_of_an_analytic_scene_meets_the_targets(dist):
    intr = Intrinsics.from_fov(192, 128, 41.3, 31.3, dist)
    truth = true_depth(intr)
    step = 0.15  # ~0.7 px at this resolution: points and pixels do not line up
    pts_tls = tls_scan(step, noise_m=0.005)
    pts = scan_in_camera(pts_tls)
    spacing = tls_point_spacing(pts_tls, estimate_angular_step(pts_tls))
    result = render_ground_truth(intr, pts, spacing)
    score = score_ground_truth(result.depth, truth)
    assert score.passes(), score
    assert result.n_visible < result.n_points  # some points were hidden from the camera
    raw = score_ground_truth(zbuffer(intr, pts), truth)
    assert not raw.passes() and raw.leak_fraction > 3 * score.leak_fraction  # plain z-buffer


def test_render_ground_truth_rejects_bad_spacing():
    intr = Intrinsics.from_fov(16, 12, 40.0, 30.0)
    with pytest.raises(RenderError, match="spacing_m"):
        render_ground_truth(intr, np.zeros((4, 3)), np.ones(3))
    empty = render_ground_truth(intr, np.zeros((0, 3)), 0.01)
    assert empty.depth.shape == (12, 16) and not empty.depth.any()
