"""Depth rendering for the dataset: the partial depth of a camera frame (MEMS points) and the
ground truth of a station frame (the aligned TLS scan), the masks that drop what the scan
cannot vouch for, and the ground truth's score against a known truth.

Every depth map here is (H, W) z-depth in metres along the camera's optical axis, 0 = no depth.

Modules:
    zbuffer       the z-buffer and the projection of points to pixels (`rig.camera`'s projection)
    partial       the model's input depth: z-buffered MEMS points, occluded ones removed
    scan          a TLS scan from its scanner: angular step, point spacing, range image
    ground_truth  the TLS ground truth: splats, visibility, local affine fits (and its settings)
    masks         the scanner-shadow, dynamic-object and camera-motion masks
    score         a ground truth against the true depth: relative error, leaks, coverage
"""

from dataset.errors import RenderError
from dataset.render.ground_truth import GroundTruthConfig, GroundTruthRender, render_ground_truth
from dataset.render.masks import (
    disk,
    dynamic_mask,
    invalidate,
    motion_masks,
    scanned_movers,
    seen_through,
)
from dataset.render.partial import PartialDepthConfig, remove_occluded, render_partial_depth
from dataset.render.scan import ScanView, estimate_angular_step, spherical, tls_point_spacing
from dataset.render.score import GroundTruthScore, score_ground_truth
from dataset.render.zbuffer import (
    MAX_RANGE_M,
    PixelPoints,
    project_to_pixels,
    zbuffer,
)

__all__ = [
    "MAX_RANGE_M",
    "GroundTruthConfig",
    "GroundTruthRender",
    "GroundTruthScore",
    "PartialDepthConfig",
    "PixelPoints",
    "RenderError",
    "ScanView",
    "disk",
    "dynamic_mask",
    "estimate_angular_step",
    "invalidate",
    "motion_masks",
    "project_to_pixels",
    "remove_occluded",
    "render_ground_truth",
    "render_partial_depth",
    "scanned_movers",
    "score_ground_truth",
    "seen_through",
    "spherical",
    "tls_point_spacing",
    "zbuffer",
]
