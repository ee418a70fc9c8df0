"""Targetless refinement of the camera-LiDAR extrinsic `T_cam_lidar` from calibrated stations:
depth edges of the (aligned, dense) TLS scan against edges of the camera images (the edge
alignment score of Levinson & Thrun, RSS 2013).

For each station frame: the image's Canny edges give an attraction map exp(-d / tau) (d: the
distance to the nearest edge, pixels); the scan, brought into the LiDAR frame with the
station's `T_lidar_tls` and rendered at the starting extrinsic, gives its depth-discontinuity
points (the near side of each jump) with a weight. The score is the weighted mean attraction of
those points projected with a candidate extrinsic; Nelder-Mead maximises it over a 6-vector
twist `xi` (`T = exp(xi) @ T_cam_lidar`, camera frame). The uncertainty is the spread of the
optimum over bootstrap resamples of the edge points. The refinement is applied only when it
raises the score by `min_gain`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dataset.errors import DatasetError
from dataset.qa import inverse_depth_image
from rig.camera import Intrinsics, project
from rig.geometry import (
    exp_se3,
    invert,
    log_se3,
    rotation_angle_deg,
    transform_points,
    translation_error_m,
)


class RefineConfig(BaseModel):
    """How --refine-extrinsic searches. Pixels unless said otherwise."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    canny_low: int = Field(default=40, ge=0)
    canny_high: int = Field(default=120, ge=1)
    blur_px: float = Field(default=1.0, ge=0)
    attraction_px: float = Field(default=2.0, gt=0)  # tau of exp(-d / tau)
    depth_jump: float = Field(default=0.1, gt=0)  # relative jump that makes a depth edge
    splat_px: int = Field(default=1, ge=0)
    step_deg: float = Field(default=0.3, gt=0)  # Nelder-Mead's first simplex
    step_m: float = Field(default=0.02, gt=0)
    # "rotation": translation stays as measured (edges of far structures barely see it);
    # "full": all six degrees of freedom
    dof: Literal["rotation", "full"] = "rotation"
    max_evaluations: int = Field(default=600, ge=10)
    bootstrap: int = Field(default=8, ge=2)
    # relative score gain to apply it: the score's own bias is ~0.1 degree (simulated 480 px
    # images), so smaller gains come from a good extrinsic and are left alone
    min_gain: float = Field(default=0.10, ge=0)
    max_edge_points: int = Field(default=20_000, ge=100)
    seed: int = 0


@dataclass(frozen=True)
class EdgeFrame:
    """One frame prepared for scoring: attraction map (H, W) float32 in [0, 1], and the depth
    edge points (K, 3) in the LiDAR frame with weights (K,)."""

    attraction: np.ndarray
    points_lidar: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class Refinement:
    """The given extrinsic, the refined one, and which one to use (`T_cam_lidar`).
    std_*: (3,) one-sigma bootstrap spread of the optimum about the camera axes."""

    T_cam_lidar_before: np.ndarray
    T_cam_lidar_refined: np.ndarray
    applied: bool
    reason: str
    score_before: float
    score_after: float
    frames: int
    std_rotation_deg: np.ndarray
    std_translation_m: np.ndarray

    @property
    def T_cam_lidar(self) -> np.ndarray:
        return self.T_cam_lidar_refined if self.applied else self.T_cam_lidar_before

    @property
    def delta_rotation_deg(self) -> float:
        return rotation_angle_deg(self.T_cam_lidar_refined, self.T_cam_lidar_before)

    @property
    def delta_translation_m(self) -> float:
        return translation_error_m(self.T_cam_lidar_refined, self.T_cam_lidar_before)


def attraction_map(image: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """exp(-d / tau) of the distance d (pixels) to the image's nearest Canny edge."""
    grey = (
        image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    )
    grey = (grey >> 8).astype(np.uint8) if grey.dtype == np.uint16 else grey.astype(np.uint8)
    if cfg.blur_px > 0:
        grey = cv2.GaussianBlur(grey, (0, 0), cfg.blur_px)
    edges = cv2.Canny(grey, cfg.canny_low, cfg.canny_high)
    dist = cv2.distanceTransform((edges == 0).astype(np.uint8), cv2.DIST_L2, 5)
    return np.exp(-dist / cfg.attraction_px).astype(np.float32)


def depth_edges(points_lidar, intrinsics: Intrinsics, T_cam_lidar, cfg: RefineConfig):
    """The points on the near side of a depth jump, seen from the camera at `T_cam_lidar`:
    (K, 3) lidar-frame points and weights in (0, 1] (the relative size of the jump)."""
    cam = transform_points(T_cam_lidar, points_lidar)
    inv = inverse_depth_image(intrinsics, cam, cfg.splat_px)
    # the farthest neighbour (smallest inverse depth, empty pixels excluded) around each pixel,
    # beyond the splat's reach (the splat spreads the near side over its border pixels)
    size = 2 * cfg.splat_px + 3
    empty = np.float32(np.finfo(np.float32).max)
    far = cv2.erode(np.where(inv > 0, inv, empty), np.ones((size, size), np.uint8))
    both = (inv > 0) & (far < empty)
    jump = np.zeros_like(inv)
    jump[both] = 1.0 - far[both] / inv[both]
    proj = project(intrinsics, cam)
    pix = np.round(proj.uv)
    ok = np.isfinite(pix).all(axis=1)
    w, h = intrinsics.size
    ok[ok] &= (pix[ok, 0] >= 0) & (pix[ok, 0] < w) & (pix[ok, 1] >= 0) & (pix[ok, 1] < h)
    idx = np.flatnonzero(ok)
    u, v = pix[idx, 0].astype(np.int64), pix[idx, 1].astype(np.int64)
    # visible: the point is the one the z-buffer kept (within 1 %)
    visible = np.abs(1.0 / proj.z[idx] - inv[v, u]) <= 0.01 * inv[v, u]
    strong = jump[v, u] >= cfg.depth_jump
    keep = idx[visible & strong]
    return points_lidar[keep], np.clip(jump[v, u][visible & strong], 0, 1)


def prepare(image, points_lidar, intrinsics, T_cam_lidar, cfg: RefineConfig) -> EdgeFrame:
    points, weights = depth_edges(points_lidar, intrinsics, T_cam_lidar, cfg)
    if len(points) > cfg.max_edge_points:
        keep = np.random.default_rng(cfg.seed).choice(
            len(points), cfg.max_edge_points, replace=False
        )
        points, weights = points[keep], weights[keep]
    return EdgeFrame(attraction_map(image, cfg), points, weights)


def score(
    frames: list[EdgeFrame], intrinsics: Intrinsics, T_cam_lidar: np.ndarray, picks=None
) -> float:
    """Weighted mean attraction of the edge points projected with `T_cam_lidar` (points that
    leave the image score 0). picks: optional per-frame index arrays (a bootstrap resample)."""
    total, weight = 0.0, 0.0
    for i, f in enumerate(frames):
        pts, w = (
            (f.points_lidar, f.weights)
            if picks is None
            else (f.points_lidar[picks[i]], f.weights[picks[i]])
        )
        uv = project(intrinsics, transform_points(T_cam_lidar, pts)).uv
        ok = np.isfinite(uv).all(axis=1)
        vals = np.zeros(len(pts), np.float32)
        if ok.any():
            m = cv2.remap(f.attraction, uv[ok, 0].astype(np.float32)[:, None],
                          uv[ok, 1].astype(np.float32)[:, None], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)  # fmt: skip
            vals[ok] = m[:, 0]
        total += float(np.sum(w * vals))
        weight += float(np.sum(w))
    return total / weight if weight > 0 else 0.0


def _maximise(frames, intrinsics, T0, cfg: RefineConfig, picks=None) -> np.ndarray:
    from scipy.optimize import minimize

    full = cfg.dof == "full"

    def twist(x):
        return x if full else np.r_[np.zeros(3), x]

    def cost(x):
        return -score(frames, intrinsics, exp_se3(twist(x)) @ T0, picks)

    steps = np.full(3, np.radians(cfg.step_deg))
    steps = np.r_[np.full(3, cfg.step_m), steps] if full else steps
    simplex = np.vstack([np.zeros(len(steps)), np.diag(steps)])
    res = minimize(cost, np.zeros(len(steps)), method="Nelder-Mead",
                   options={"initial_simplex": simplex, "maxfev": cfg.max_evaluations,
                            "xatol": 1e-6, "fatol": 1e-7})  # fmt: skip
    return exp_se3(twist(res.x)) @ T0


def refine(frames: list[EdgeFrame], intrinsics: Intrinsics, T_cam_lidar: np.ndarray,
           cfg: RefineConfig) -> Refinement:  # fmt: skip
    """Maximise the edge score from `T_cam_lidar`; apply when it gains `min_gain`."""
    frames = [f for f in frames if len(f.weights)]
    if not frames:
        raise DatasetError("extrinsic refinement: no station frame shows a depth edge of the scan")
    before = score(frames, intrinsics, T_cam_lidar)
    refined = _maximise(frames, intrinsics, T_cam_lidar, cfg)
    after = score(frames, intrinsics, refined)
    rng = np.random.default_rng(cfg.seed)
    twists = []
    for _ in range(cfg.bootstrap):
        picks = [rng.integers(0, len(f.weights), len(f.weights)) for f in frames]
        T_b = _maximise(frames, intrinsics, refined, cfg, picks)
        twists.append(_twist_between(refined, T_b))
    spread = np.std(np.array(twists), axis=0)
    gain = (after - before) / max(before, 1e-9)
    applied = gain >= cfg.min_gain
    reason = (
        f"edge score {before:.4f} -> {after:.4f} ({gain:+.1%}), "
        f"{'applied' if applied else f'kept the given extrinsic (gain below {cfg.min_gain:.0%})'}"
    )
    return Refinement(
        T_cam_lidar_before=np.asarray(T_cam_lidar, dtype=np.float64),
        T_cam_lidar_refined=refined,
        applied=applied,
        reason=reason,
        score_before=before,
        score_after=after,
        frames=len(frames),
        std_rotation_deg=np.degrees(spread[3:]),
        std_translation_m=spread[:3],
    )


def _twist_between(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """The left twist (rho, phi), camera frame, taking T_a to T_b."""
    return log_se3(T_b @ invert(T_a))
