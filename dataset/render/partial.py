"""The partial depth of a camera frame, the model's input: the MEMS points of a window around
the frame projected into the camera and z-buffered, with the points the camera cannot see
removed (parallax between the LiDAR and the camera lets far points leak between near ones).
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy import ndimage

from dataset.errors import RenderError
from dataset.render.zbuffer import MAX_RANGE_M, as_points, zbuffer
from rig.camera import Intrinsics
from rig.geometry import as_transform, transform_points


class PartialDepthConfig(BaseModel):
    """The model's input depth: the MEMS points of a window around each frame."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    window_ms: float = Field(default=100.0, gt=0)  # the Tele-15 covers ~99 % of its FoV in 0.1 s
    max_offset_ms: float = Field(default=50.0, ge=0)  # no point this close to the frame: flagged
    z_min_m: float = Field(default=0.5, gt=0)
    z_max_m: float = Field(default=MAX_RANGE_M, gt=0)
    visibility_kernel: int = Field(default=5, ge=1)  # odd; 1 disables the occlusion removal
    visibility_threshold: float = Field(default=0.1, ge=0)

    @model_validator(mode="after")
    def _odd(self) -> PartialDepthConfig:
        if self.visibility_kernel % 2 == 0:
            raise ValueError(f"visibility_kernel must be odd, got {self.visibility_kernel}")
        return self


def remove_occluded(
    depth: np.ndarray, *, kernel: int = 5, rel_threshold: float = 0.1
) -> np.ndarray:
    """Drop depths that lie behind a nearer depth in their k x k neighbourhood.

    depth: (H, W) float32 metres, 0 = empty. A pixel is kept when its depth is at most
    (1 + rel_threshold) times the smallest depth within the kernel x kernel window around it:
    far points that leak between near ones (parallax between the LiDAR and the camera) fail the
    test. Returns a new (H, W) float32 map.
    """
    if kernel < 1 or kernel % 2 == 0:
        raise RenderError(f"remove_occluded: kernel must be a positive odd size, got {kernel}")
    if not rel_threshold >= 0:
        raise RenderError(f"remove_occluded: rel_threshold must be >= 0, got {rel_threshold}")
    d = np.asarray(depth, dtype=np.float32)
    filled = np.where(d > 0, d, np.inf).astype(np.float32)
    local_min = ndimage.minimum_filter(filled, size=kernel, mode="constant", cval=np.inf)
    keep = (d > 0) & (d <= local_min * np.float32(1.0 + rel_threshold))
    return np.where(keep, d, np.float32(0.0)).astype(np.float32)


def render_partial_depth(
    intrinsics: Intrinsics,
    points_lidar: np.ndarray,
    T_cam_lidar: np.ndarray,
    cfg: PartialDepthConfig | None = None,
) -> np.ndarray:
    """The model's input depth: LiDAR points projected into the camera, z-buffered, with the
    points the camera cannot see removed (`remove_occluded`; cfg: the depth range and the
    visibility test).

    points_lidar: (N, 3) metres, LiDAR frame (the MEMS points of the window associated with the
    frame), rendered in float32. T_cam_lidar: (4, 4). Returns (H, W) float32 metres, 0 = no
    point.
    """
    cfg = cfg or PartialDepthConfig()
    T = as_transform(T_cam_lidar, "T_cam_lidar")
    points = as_points(points_lidar, "render_partial_depth").astype(np.float32, copy=False)
    depth = zbuffer(intrinsics, transform_points(T, points), z_min=cfg.z_min_m, z_max=cfg.z_max_m)
    if cfg.visibility_kernel <= 1:
        return depth
    return remove_occluded(
        depth, kernel=cfg.visibility_kernel, rel_threshold=cfg.visibility_threshold
    )
