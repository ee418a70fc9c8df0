"""Projective geometry for self-supervised depth: backprojection, projection, warping.

Frames: a camera frame is x right, y down, z forward (OpenCV). Pixel (u, v) is the column and row
of a pixel centre, u in [0, W-1]. `T_src_tgt` (B, 4, 4) maps points from the target camera frame
into the source camera frame.

Sampling uses `grid_sample(..., align_corners=True)` with pixel coordinates normalised by (W-1)
and (H-1): Monodepth2's convention (its `Project3D`; reference notes Part B §1.8), where -1 and +1
are the centres of the first and last pixels.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula. axis_angle: (B, 3) radians (direction = axis, norm = angle) -> (B, 3, 3)."""
    angle = axis_angle.norm(dim=-1, keepdim=True)  # (B, 1)
    # At zero angle the axis is undefined; the limit of the formula is the identity, which the
    # small epsilon gives (sin/angle -> 1 is not needed: the skew terms vanish with the angle).
    axis = axis_angle / angle.clamp_min(1e-7)
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).view(-1, 3, 3)
    s = torch.sin(angle)[..., None]
    c = torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(skew)
    return eye + s * skew + (1.0 - c) * (skew @ skew)


def pose_to_matrix(
    axis_angle: torch.Tensor, translation: torch.Tensor, invert: bool = False
) -> torch.Tensor:
    """(B, 3) axis-angle and (B, 3) translation (metres) -> (B, 4, 4) rigid transform [R | t].

    With `invert`, returns the inverse [R^T | -R^T t]: the pose network predicts the motion of
    the pair in temporal order, so the transform for the previous frame is the inverse one
    (Monodepth2 `transformation_from_parameters`).
    """
    rot = axis_angle_to_matrix(axis_angle)
    out = torch.zeros(rot.shape[0], 4, 4, dtype=rot.dtype, device=rot.device)
    if invert:
        rot_t = rot.transpose(1, 2)
        out[:, :3, :3] = rot_t
        out[:, :3, 3] = -(rot_t @ translation.unsqueeze(-1)).squeeze(-1)
    else:
        out[:, :3, :3] = rot
        out[:, :3, 3] = translation
    out[:, 3, 3] = 1.0
    return out


def pixel_grid(height: int, width: int, offset_xy: torch.Tensor, dtype, device) -> torch.Tensor:
    """Homogeneous pixel coordinates of a crop. offset_xy: (B, 2) crop origin (x0, y0) in the full
    image, pixels -> (B, 3, H*W) with rows u, v, 1 in full-image pixel coordinates."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    uv = torch.stack([u.reshape(-1), v.reshape(-1)], dim=0)  # (2, HW)
    uv = uv.unsqueeze(0) + offset_xy.to(dtype).unsqueeze(-1)  # (B, 2, HW)
    ones = torch.ones_like(uv[:, :1])
    return torch.cat([uv, ones], dim=1)


def backproject(
    depth: torch.Tensor, K: torch.Tensor, offset_xy: torch.Tensor | None = None
) -> torch.Tensor:
    """depth: (B, 1, h, w) metres (a crop of the image whose intrinsics are K (B, 3, 3), with its
    top-left pixel at offset_xy (B, 2)) -> (B, 3, h*w) points in the camera frame, metres."""
    b, _, h, w = depth.shape
    if offset_xy is None:
        offset_xy = torch.zeros(b, 2, dtype=depth.dtype, device=depth.device)
    pix = pixel_grid(h, w, offset_xy, depth.dtype, depth.device)
    rays = torch.linalg.inv(K.to(depth.dtype)) @ pix
    return rays * depth.reshape(b, 1, -1)


def project(
    points: torch.Tensor, K: torch.Tensor, eps: float = 1e-7
) -> tuple[torch.Tensor, torch.Tensor]:
    """points: (B, 3, N) camera frame, metres -> pixels (B, 2, N) and depth z (B, 1, N)."""
    cam = K.to(points.dtype) @ points
    z = cam[:, 2:3]
    return cam[:, :2] / (z + eps), z


def warp(
    source: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    T_src_tgt: torch.Tensor,
    offset_xy: torch.Tensor | None = None,
) -> torch.Tensor:
    """Synthesise the target view (or a crop of it) by sampling a full source image.

    source: (B, C, H, W) full source image; depth: (B, 1, h, w) target depth, metres, of the crop
    at offset_xy (B, 2) of the full target image (None: the full image, h, w = H, W);
    K: (B, 3, 3) intrinsics of the full image; T_src_tgt: (B, 4, 4) -> (B, C, h, w).
    Points that leave the source are clamped to its border (Monodepth2's padding_mode="border").
    """
    b, _, h, w = depth.shape
    height, width = source.shape[-2:]
    pts = backproject(depth, K, offset_xy)
    pts = T_src_tgt[:, :3, :3].to(pts.dtype) @ pts + T_src_tgt[:, :3, 3:].to(pts.dtype)
    pix, _ = project(pts, K)
    grid_x = pix[:, 0] / (width - 1) * 2.0 - 1.0
    grid_y = pix[:, 1] / (height - 1) * 2.0 - 1.0
    grid = torch.stack([grid_x, grid_y], dim=-1).view(b, h, w, 2)
    return F.grid_sample(
        source, grid.to(source.dtype), mode="bilinear", padding_mode="border", align_corners=True
    )


def scale_intrinsics(K: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Intrinsics of the image resized by (sx, sy), under the pixel-centre convention
    u' + 0.5 = sx (u + 0.5). K: (..., 3, 3)."""
    out = K.clone()
    out[..., 0, 0] *= sx
    out[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    out[..., 1, 1] *= sy
    out[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return out
