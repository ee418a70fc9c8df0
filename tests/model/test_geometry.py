"""Backprojection, projection and warping (align_corners=True), axis-angle rotations."""

from __future__ import annotations

import math

import torch

from model.geometry import (
    axis_angle_to_matrix,
    backproject,
    pose_to_matrix,
    project,
    scale_intrinsics,
    warp,
)


def _K(h: int, w: int, f: float = 50.0) -> torch.Tensor:
    return torch.tensor([[[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]]])


def test_axis_angle_quarter_turn_about_z():
    R = axis_angle_to_matrix(torch.tensor([[0.0, 0.0, math.pi / 2]]))[0]
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    assert torch.allclose(R, expected, atol=1e-6)


def test_axis_angle_zero_is_identity_and_rotations_are_orthonormal():
    aa = torch.tensor([[0.0, 0.0, 0.0], [0.3, -0.2, 0.5], [1.0, 2.0, -0.5]])
    R = axis_angle_to_matrix(aa)
    assert torch.allclose(R[0], torch.eye(3))
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(3, 3, 3), atol=1e-6)
    assert torch.allclose(torch.linalg.det(R), torch.ones(3), atol=1e-6)


def test_pose_inverse():
    aa, t = torch.tensor([[0.1, -0.3, 0.2]]), torch.tensor([[0.5, -1.0, 2.0]])
    T, Tinv = pose_to_matrix(aa, t), pose_to_matrix(aa, t, invert=True)
    assert torch.allclose(T @ Tinv, torch.eye(4)[None], atol=1e-6)


def test_backproject_project_roundtrip_with_offset():
    K = _K(10, 12)
    depth = torch.full((1, 1, 4, 5), 7.0)
    pts = backproject(depth, K, torch.tensor([[3.0, 2.0]]))
    pix, z = project(pts, K)
    assert torch.allclose(z, torch.full_like(z, 7.0))
    # Pixel (row 0, col 0) of the crop is (u, v) = (3, 2) in the image.
    assert torch.allclose(pix[0, :, 0], torch.tensor([3.0, 2.0]), atol=1e-4)
    assert torch.allclose(pix[0, :, -1], torch.tensor([7.0, 5.0]), atol=1e-4)


def test_warp_identity_reproduces_source_exactly():
    src = torch.rand(1, 3, 9, 11)
    out = warp(src, torch.full((1, 1, 9, 11), 4.0), _K(9, 11), torch.eye(4)[None])
    assert torch.allclose(
        out, src, atol=1e-5
    )  # align_corners=True: pixel centres map to themselves


def test_warp_translation_shifts_fronto_parallel_plane_by_f_t_over_z():
    # A plane at z = 10 m, camera moved so that source pixels sit f*tx/z = 50 * 0.4 / 10 = 2 px
    # to the right: the warped target at column u shows source column u + 2.
    h, w = 6, 16
    src = torch.arange(w, dtype=torch.float32).view(1, 1, 1, w).expand(1, 1, h, w).contiguous()
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = 0.4
    out = warp(src, torch.full((1, 1, h, w), 10.0), _K(h, w), T)
    assert torch.allclose(out[0, 0, :, : w - 2], src[0, 0, :, 2:], atol=1e-4)


def test_warp_of_a_crop_equals_the_crop_of_the_full_warp():
    src = torch.rand(1, 3, 12, 14)
    depth = 3.0 + torch.rand(1, 1, 12, 14)
    T = pose_to_matrix(torch.tensor([[0.01, 0.02, -0.01]]), torch.tensor([[0.1, 0.0, 0.2]]))
    full = warp(src, depth, _K(12, 14), T)
    part = warp(src, depth[..., 3:9, 4:10], _K(12, 14), T, torch.tensor([[4.0, 3.0]]))
    assert torch.allclose(part, full[..., 3:9, 4:10], atol=1e-5)


def test_scale_intrinsics_pixel_centre_convention():
    K = _K(10, 20)
    K2 = scale_intrinsics(K, 0.5, 0.5)
    assert float(K2[0, 0, 0]) == 25.0
    assert float(K2[0, 0, 2]) == (9.5 + 0.5) * 0.5 - 0.5  # the image centre stays the centre
