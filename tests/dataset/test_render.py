"""Tests of dataset.render: the z-buffer, occlusion removal, partial depth, TLS ground truth,
moving-object invalidation and the ground-truth score."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dataset.render import (
    RenderError,
    dynamic_mask,
    estimate_angular_step,
    invalidate,
    project_to_pixels,
    remove_occluded,
    render_ground_truth,
    render_partial_depth,
    score_ground_truth,
    tls_point_spacing,
    zbuffer,
)
from rig.camera import Intrinsics, pixel_rays, project, unproject_pixels
from rig.geometry import T_cam_lidar_nominal, invert, make_T, transform_points

DIST = (-0.12, 0.05, 0.001, -0.0005, 0.0)


# --- an analytic scene: boxes on a ground plane, ray-cast exactly --------------------------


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


# --- z-buffer ----------------------------------------------------------------------------------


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


# --- occlusion removal and partial depth -------------------------------------------------------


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
    got = render_partial_depth(intr, pts, T_cam_lidar, visibility_kernel=7)
    panel = np.zeros_like(raw, dtype=bool)
    proj = project(intr, transform_points(T_cam_lidar, near)).uv
    lo, hi = np.floor(proj.min(0)).astype(int) + 2, np.ceil(proj.max(0)).astype(int) - 2
    panel[lo[1] : hi[1], lo[0] : hi[0]] = True
    assert np.sum(panel & (raw > 20)) > 20  # the raw projection does leak ...
    assert np.sum(panel & (got > 20)) == 0  # ... the partial depth does not
    assert np.sum(panel & (got > 0)) > 100
    assert np.sum(~panel & (got > 30)) > 0.5 * np.sum(~panel & (raw > 30))


# --- ground truth -----------------------------------------------------------------------------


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


# --- moving objects ----------------------------------------------------------------------------


def test_dynamic_mask_finds_objects_present_in_one_source_only():
    gt = np.full((60, 80), 30.0, np.float32)
    gt[10:20, 50:60] = 12.0  # a parked car in the scan, gone during the drive
    live = np.zeros_like(gt)
    rows, cols = np.mgrid[2:58:4, 2:78:4]
    live[rows, cols] = 30.0 * (1 + 0.002)  # agrees with the scan within the tolerance
    live[40:50, 10:20][::4, ::4] = 8.0  # a pedestrian in the drive, absent from the scan
    live[10:20, 50:60][::4, ::4] = 30.0  # where the car was, the drive sees the wall
    mask = dynamic_mask(live, gt, dilate_px=3)
    assert mask[42:48, 12:18].all()  # the pedestrian's region
    assert mask[12:18, 52:58].all()  # the vanished car's region
    assert not mask[30:36, 30:40].any()  # agreeing points invalidate nothing
    out = invalidate(gt, mask)
    assert out[44, 14] == 0 and out[33, 35] == 30.0 and gt[44, 14] == 30.0
    # A live point with no ground truth nearby cannot be judged.
    assert not dynamic_mask(live, np.zeros_like(gt)).any()
    with pytest.raises(RenderError, match="one size"):
        dynamic_mask(live, gt[:10])


def _station_frames(k: int, car_cols, rng) -> np.ndarray:
    """k frames (k, 40, 60, 3) uint8 of a still camera: a textured street with a bright car
    (rows 20-27, 8 columns wide) at column car_cols[i] in frame i (None: absent), each frame
    with its own exposure gain and sensor noise."""
    base = np.clip(60 + 40 * np.sin(np.arange(60) / 3.0)[None, :] + np.arange(40)[:, None], 0, 255)
    frames = []
    for c in car_cols[:k]:
        img = np.repeat(base[..., None], 3, axis=2).astype(np.float64)
        if c is not None:
            img[20:28, c : c + 8] = (230.0, 40.0, 40.0)
        img = img * (1 + rng.uniform(-0.02, 0.02)) + rng.normal(0, 1.5, img.shape)
        frames.append(np.clip(np.round(img), 0, 255).astype(np.uint8))
    return np.stack(frames)


def test_motion_masks_find_what_moves_in_each_frame_only():
    from dataset.render import motion_masks

    rng = np.random.default_rng(3)
    cols = [None, None, 5, 15, 25, None, None]
    moved = motion_masks(_station_frames(7, cols, rng))
    assert moved.shape == (7, 40, 60)
    for k, c in enumerate(cols):
        if c is None:
            assert not moved[k].any(), k  # gain jitter and noise are not motion
        else:
            assert moved[k, 21:27, c + 1 : c + 7].all()  # the car, inside its blur margin
            outside = np.ones((40, 60), bool)
            outside[18:30, max(c - 2, 0) : c + 10] = False
            assert not moved[k][outside].any()
    # Too few frames for a median: nothing can be told.
    assert not motion_masks(_station_frames(2, [None, 5], rng)).any()
    with pytest.raises(RenderError, match="expected frames"):
        motion_masks(np.zeros((5, 4)))


def test_scanned_movers_flags_points_taken_while_their_pixel_saw_motion():
    from dataset.render import scanned_movers

    k, h, w = 5, 4, 6
    times = np.array([100, 200, 300, 400, 500])
    moved = np.zeros((k, h, w), bool)
    moved[2, 1, 1] = True  # something passes pixel (1, 1) in the frame at t = 300
    moved[4, 3, 5] = True  # and pixel (3, 5) in the last frame
    pixel = np.array([1 * w + 1, 1 * w + 1, 1 * w + 1, 3 * w + 5, 3 * w + 5, 0])
    t_pts = np.array([250, 350, 160, 480, 5000, 2000])
    got = scanned_movers(pixel, t_pts, times, moved)
    want = np.zeros((h, w), bool)
    # 250 and 350 lie next to the frame at 300; 160 does not (frames at 100 and 200).
    want[1, 1] = True
    # 5000 and 2000 lie outside the frames (more than one interval away): any motion at
    # their pixel counts; (3, 5) moved, (0, 0) never did.
    want[3, 5] = True
    np.testing.assert_array_equal(got, want)
    only_160 = scanned_movers(pixel[2:3], t_pts[2:3], times, moved)
    assert not only_160.any()
    with pytest.raises(RenderError, match="increasing frame times"):
        scanned_movers(pixel, t_pts, times[::-1], moved)


# --- the score ---------------------------------------------------------------------------------


def test_score_ground_truth_figures():
    truth = np.zeros((10, 10), np.float32)
    truth[:, :8] = 100.0  # 80 pixels seen
    truth[:, 8] = 400.0  # 10 pixels beyond the coverage range
    gt = np.zeros_like(truth)
    gt[:5, :8] = 101.0  # 40 pixels, 1 % off
    gt[5, :4] = 120.0  # 4 leaks (20 % off)
    gt[0, 9] = 50.0  # depth where the truth has none: a leak
    s = score_ground_truth(gt, truth)
    assert s.n_valid == 45 and s.n_seen == 80
    assert s.coverage == pytest.approx(44 / 80)
    assert s.leak_fraction == pytest.approx(5 / 45)
    assert s.mean_rel_error == pytest.approx((40 * 0.01 + 4 * 0.2) / 44, rel=1e-5)
    assert not s.passes()
    with pytest.raises(RenderError, match="shapes differ"):
        score_ground_truth(gt, truth[:5])


def test_seen_through_drops_depth_behind_a_surface_the_scanner_never_sampled():
    from dataset.render import ScanView, seen_through

    intr = Intrinsics.from_fov(160, 120, 50.0, 38.0)
    box = ((8.0, -3.5, 0.0), (12.0, -1.5, 1.5))  # a parked car, front right of the camera
    wall = ((40.0, -30.0, 0.0), (41.0, 30.0, 20.0))
    scanner = np.array([2.0, -6.0, 4.0])  # high on the right: it sees over the car's roof
    az = np.radians(np.arange(-80.0, 80.0, 0.15))
    el = np.radians(np.arange(-60.0, 30.0, 0.15))
    A, E = np.meshgrid(az, el)
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    t = ray_cast(scanner, d, [box, wall])
    ok = np.isfinite(t)
    pts_tls = d[ok] * t[ok, None]  # scanner frame: world axes, origin at the scanner
    T_world_tls = make_T(np.eye(3), scanner)
    T_cam_tls = invert(T_WORLD_CAM) @ T_world_tls
    pts = transform_points(T_cam_tls, pts_tls).astype(np.float32)
    truth = true_depth(intr, boxes=[box, wall])
    step = math.radians(0.15)
    gt = render_ground_truth(intr, pts, tls_point_spacing(pts_tls, step)).depth
    # The camera sees the car's left flank, which the scanner never sampled: the ground the
    # scanner saw behind the car (over its roof) lands there.
    behind = (gt > 0) & (gt > truth * 1.05)
    assert behind.sum() > 50
    ok = seen_through(intr, gt, ScanView.of(pts_tls, step), invert(T_cam_tls))
    assert not (behind & ok).any()
    kept = (gt > 0) & ok
    assert kept.sum() > 0.8 * (gt > 0).sum() - behind.sum()  # the rest stays
    assert score_ground_truth(np.where(ok, gt, 0), truth).leak_fraction < 0.005
