"""QA pictures: the depth-edge test and the overlay's blending, on hand-made inverse depth."""

import numpy as np

from dataset.calibration.qa import depth_edges, overlay
from rig.camera import Intrinsics


def test_depth_edges_mark_the_near_side_of_a_jump_only():
    inv = np.full((6, 8), 1 / 50.0, np.float32)  # a far wall
    inv[:, :3] = 1 / 5.0  # a near box on the left
    inv[0, 6] = 0.0  # a hole: no edge against nothing
    inv[3, 5] = inv[3, 5] * 1.05  # a 5 % step: below the threshold
    edges = depth_edges(inv, 0.08)
    assert edges[:, 2].all() and edges.sum() == 6  # the box's last column, nothing else


def test_overlay_blends_the_image_and_draws_the_edges_white():
    intr = Intrinsics(width=40, height=30, fx=30.0, fy=30.0, cx=20.0, cy=15.0)
    image = np.full((30, 40, 3), 100, np.uint8)
    # a wall at 20 m filling the view, a near square at 5 m in the middle
    u, v = np.meshgrid(np.arange(40) + 0.0, np.arange(30) + 0.0)
    wall = np.stack([(u - 20) / 30 * 20, (v - 15) / 30 * 20, np.full_like(u, 20.0)], -1)
    box = wall[10:20, 15:25] / 4.0
    pts = np.concatenate([wall.reshape(-1, 3), box.reshape(-1, 3)])
    out = overlay(image, intr, np.eye(4), pts, radius=0)
    white = (out == 255).all(axis=2)
    assert white[10:20, 15:25].any() and not white[:5].any()  # edges on the box only
    coloured = out[2, 2].astype(int)
    assert not (coloured == 100).all() and not (coloured == 255).all()  # blended, not opaque
