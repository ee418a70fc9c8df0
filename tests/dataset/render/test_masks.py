"""The masks: what moved between the scan and the drive, what moves in a station's frames,
the scan points taken while their pixel saw motion, and the scanner's shadows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dataset.errors import RenderError
from dataset.render.ground_truth import render_ground_truth
from dataset.render.masks import (
    dynamic_mask,
    invalidate,
    motion_masks,
    scanned_movers,
    seen_through,
)
from dataset.render.scan import ScanView, tls_point_spacing
from dataset.render.score import score_ground_truth
from rig.camera import Intrinsics
from rig.geometry import invert, make_T, transform_points
from tests.dataset.render.scene import T_WORLD_CAM, ray_cast, true_depth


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


def test_seen_through_drops_depth_behind_a_surface_the_scanner_never_sampled():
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
