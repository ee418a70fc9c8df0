"""Targetless refinement of the camera-LiDAR extrinsic `T_cam_lidar` from calibrated stations:
the (aligned, dense) TLS scan of each station against the camera frames taken there.

Two scores, maximised by Nelder-Mead over a 6-vector twist `xi` (`T = exp(xi) @ T_cam_lidar`,
camera frame; by default its rotation part only):
- "mi" (default): the mutual information between the scan's reflectance and the image's grey
  levels at the scan points the camera sees (Pandey et al., AAAI 2012), coarse to fine over
  blurred copies of the image. Both see the same materials, so the statistical dependence is
  sharpest where every point samples its own surface. Roll, which moves pixels least, is its
  weak axis.
- "edges": depth edges of the scan (the near side of each jump, rendered at the starting
  extrinsic) against an attraction map exp(-d / tau) of the image's Canny edges (the edge
  alignment of Levinson & Thrun, RSS 2013). It needs no reflectance, and is what a scan without
  intensity gets, but it has a bias of its own.
The uncertainty is the spread of the optimum over bootstrap resamples of the points. The
refinement is applied only when it raises the score by more than `gain_to_apply` and its spread
stays within `max_std_deg`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from dataset.calibration.config import RefineConfig
from dataset.calibration.qa import NEAR_M, inverse_depth_image
from dataset.errors import DatasetError
from dataset.render.zbuffer import project_to_pixels, zbuffer
from rig.camera import Intrinsics, project
from rig.geometry import (
    exp_se3,
    invert,
    log_se3,
    rotation_angle_deg,
    transform_points,
    translation_error_m,
)


@dataclass(frozen=True)
class EdgeFrame:
    """One frame prepared for scoring: attraction map (H, W) float32 in [0, 1], and the depth
    edge points (K, 3) in the LiDAR frame with weights (K,)."""

    attraction: np.ndarray
    points_lidar: np.ndarray
    weights: np.ndarray


@dataclass(frozen=True)
class MiFrame:
    """One frame prepared for the mutual information: the scan points the camera sees (K, 3),
    LiDAR frame, their reflectance bins (K,) int64 (ranks, so the file's unit does not matter),
    and the grey image (H, W) float32 in [0, 256) at each level's blur."""

    points_lidar: np.ndarray
    bins: np.ndarray
    greys: tuple[np.ndarray, ...]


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
    method: str = "mi"

    @property
    def T_cam_lidar(self) -> np.ndarray:
        return self.T_cam_lidar_refined if self.applied else self.T_cam_lidar_before

    @property
    def delta_rotation_deg(self) -> float:
        return float(rotation_angle_deg(self.T_cam_lidar_refined, self.T_cam_lidar_before))

    @property
    def delta_translation_m(self) -> float:
        return float(translation_error_m(self.T_cam_lidar_refined, self.T_cam_lidar_before))


def attraction_map(image: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """exp(-d / tau) of the distance d (pixels) to the image's nearest Canny edge."""
    grey = _grey(image).astype(np.uint8)
    blurred = cv2.GaussianBlur(grey, (0, 0), cfg.blur_px) if cfg.blur_px > 0 else grey
    edges = cv2.Canny(blurred, cfg.canny_low, cfg.canny_high)
    dist = cv2.distanceTransform((edges == 0).astype(np.uint8), cv2.DIST_L2, 5)
    return np.exp(-dist / cfg.attraction_px).astype(np.float32)


def _in_image(
    intrinsics: Intrinsics, points_cam: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The points (N, 3) (camera frame, projected in float64, at least `NEAR_M` away) that
    land in the image: their indices (M,), depths z (M,) and pixel's column u and row v (M,)
    int64."""
    pp = project_to_pixels(
        intrinsics, np.asarray(points_cam, np.float64), z_min=NEAR_M, z_max=np.inf
    )
    v, u = np.divmod(pp.pixel.astype(np.int64), intrinsics.width)
    return pp.source, pp.z, u, v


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
    idx, z, u, v = _in_image(intrinsics, cam)
    # visible: the point is the one the z-buffer kept (within 1 %)
    visible = np.abs(1.0 / z - inv[v, u]) <= 0.01 * inv[v, u]
    strong = jump[v, u] >= cfg.depth_jump
    keep = idx[visible & strong]
    return points_lidar[keep], np.clip(jump[v, u][visible & strong], 0, 1)


def _grey(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 grey levels in [0, 256) of an RGB or grey, 8- or 16-bit frame."""
    grey = (
        image if image.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    )
    if grey.dtype == np.uint16:
        return (grey.astype(np.float32) / 256.0).astype(np.float32)
    return grey.astype(np.float32)


def seen_points(points_lidar, intrinsics: Intrinsics, T_cam_lidar, max_range_m: float):
    """Indices of the points the camera sees at `T_cam_lidar`: in the image, within
    `max_range_m`, and the nearest of their pixel (within 1 %). Which points hide which depends on
    the camera's position, not its rotation, so the set holds for the small rotations the
    refinement tries."""
    cam = transform_points(T_cam_lidar, points_lidar).astype(np.float32)
    zb = zbuffer(intrinsics, cam, z_min=0.5, z_max=max_range_m)
    idx, z, u, v = _in_image(intrinsics, cam)
    nearest = zb[v, u]
    return idx[(z <= max_range_m) & (np.abs(z - nearest) <= 0.01 * nearest)]


def prepare_mi(image, points_lidar, intensity, intrinsics, T_cam_lidar, cfg: RefineConfig):
    """One frame for the mutual information (see `MiFrame`). image: one frame, or a list of
    frames of the same still camera (their grey levels are averaged: less noise, and one set of
    points to score instead of one per frame). intensity: (N,) the scan's reflectance, any
    unit."""
    idx = seen_points(points_lidar, intrinsics, T_cam_lidar, cfg.mi_max_range_m)
    if len(idx) > cfg.mi_max_points:
        idx = np.random.default_rng(cfg.seed).choice(idx, cfg.mi_max_points, replace=False)
    values = np.asarray(intensity, dtype=np.float64)[idx]
    ranks = np.empty(len(idx), np.int64)
    ranks[np.argsort(values, kind="stable")] = np.arange(len(idx))
    bins = ranks * cfg.mi_bins // max(len(idx), 1)
    images = image if isinstance(image, list | tuple) else [image]
    grey = np.mean([_grey(im) for im in images], axis=0).astype(np.float32)
    greys = tuple(
        cv2.GaussianBlur(grey, (0, 0), blur) if blur > 0 else grey for blur, _ in cfg.mi_levels
    )
    return MiFrame(np.asarray(points_lidar, np.float64)[idx], bins.astype(np.int64), greys)


def prepare(image, points_lidar, intrinsics, T_cam_lidar, cfg: RefineConfig, intensity=None):
    """One station frame for `cfg.method`'s score: a MiFrame (needs the scan's `intensity`;
    `image` may be a list of a still camera's frames, see `prepare_mi`) or an EdgeFrame (one
    image)."""
    if cfg.method == "mi":
        if intensity is None:
            raise DatasetError("extrinsic refinement 'mi' needs the scan's reflectance; got none")
        return prepare_mi(image, points_lidar, intensity, intrinsics, T_cam_lidar, cfg)
    points, weights = depth_edges(points_lidar, intrinsics, T_cam_lidar, cfg)
    if len(points) > cfg.max_edge_points:
        keep = np.random.default_rng(cfg.seed).choice(
            len(points), cfg.max_edge_points, replace=False
        )
        points, weights = points[keep], weights[keep]
    return EdgeFrame(attraction_map(image, cfg), points, weights)


def _bilinear(img: np.ndarray, uv: np.ndarray):
    """Samples of img (H, W) at uv (K, 2) pixels, and which uv lie inside (K,) bool.
    (cv2.remap cannot take a K x 1 map of more than 32767 points.)"""
    h, w = img.shape
    x, y = uv[:, 0], uv[:, 1]
    ok = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (x < w - 1) & (y >= 0) & (y < h - 1)
    x, y = x[ok], y[ok]
    x0, y0 = x.astype(np.int64), y.astype(np.int64)
    fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return top * (1 - fy) + bottom * fy, ok


def mutual_information(a: np.ndarray, b: np.ndarray, bins: int) -> float:
    """MI (nats) of two (K,) int arrays of bins in [0, bins), from their joint histogram."""
    joint = np.bincount(a * bins + b, minlength=bins * bins).reshape(bins, bins)
    p = joint / max(joint.sum(), 1)
    outer = p.sum(axis=1, keepdims=True) @ p.sum(axis=0, keepdims=True)
    nz = p > 0
    return float(np.sum(p[nz] * np.log(p[nz] / outer[nz])))


def mi_score(frames: list[MiFrame], intrinsics, T_cam_lidar, picks=None, level: int = -1,
             bins: int = 32) -> float:  # fmt: skip
    """Mean over frames of the MI between the points' reflectance bins and the grey level
    (same number of bins over [0, 256)) where they project with `T_cam_lidar`."""
    total = 0.0
    for i, f in enumerate(frames):
        pts, rb = (f.points_lidar, f.bins) if picks is None else (
            f.points_lidar[picks[i]], f.bins[picks[i]])  # fmt: skip
        grey, ok = _bilinear(
            f.greys[level], project(intrinsics, transform_points(T_cam_lidar, pts)).uv
        )
        gb = np.clip((grey * (bins / 256.0)).astype(np.int64), 0, bins - 1)
        total += mutual_information(rb[ok], gb, bins)
    return total / len(frames)


def edge_score(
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
        vals, ok = _bilinear(f.attraction, uv)
        total += float(np.sum(w[ok] * vals))
        weight += float(np.sum(w))
    return total / weight if weight > 0 else 0.0


def score(frames, intrinsics: Intrinsics, T_cam_lidar: np.ndarray, picks=None, level=-1,
          bins: int = 32) -> float:  # fmt: skip
    """The frames' score at `T_cam_lidar` (MI for MiFrames, edge attraction for EdgeFrames)."""
    if isinstance(frames[0], MiFrame):
        return mi_score(frames, intrinsics, T_cam_lidar, picks, level, bins)
    return edge_score(frames, intrinsics, T_cam_lidar, picks)


def _nelder_mead(cost, n: int, steps: np.ndarray, max_evaluations: int, xatol=1e-6, fatol=1e-7):
    from scipy.optimize import minimize

    simplex = np.vstack([np.zeros(n), np.diag(steps)])
    res = minimize(cost, np.zeros(n), method="Nelder-Mead",
                   options={"initial_simplex": simplex, "maxfev": max_evaluations,
                            "xatol": xatol, "fatol": fatol})  # fmt: skip
    return res.x


def _maximise(frames, intrinsics, T0, cfg: RefineConfig, picks=None, fine_only=False):
    full = cfg.dof == "full"

    def twist(x):
        return x if full else np.r_[np.zeros(3), x]

    def steps(step_deg):
        rot = np.full(3, np.radians(step_deg))
        return np.r_[np.full(3, cfg.step_m * step_deg / cfg.step_deg), rot] if full else rot

    T = T0
    if isinstance(frames[0], MiFrame):
        levels = list(enumerate(cfg.mi_levels))
        for k, (_, step_deg) in levels[-1:] if fine_only else levels:

            def mi_cost(x, k=k, T=T):
                return -mi_score(frames, intrinsics, exp_se3(twist(x)) @ T, picks, k, cfg.mi_bins)

            # 1e-5 rad is 0.0006 degree, far below what the score can tell apart
            x = _nelder_mead(
                mi_cost, 6 if full else 3, steps(step_deg), cfg.max_evaluations, 1e-5, 1e-5
            )
            T = exp_se3(twist(x)) @ T
        return T

    def cost(x):
        return -edge_score(frames, intrinsics, exp_se3(twist(x)) @ T0, picks)

    x = _nelder_mead(cost, 6 if full else 3, steps(cfg.step_deg), cfg.max_evaluations)
    return exp_se3(twist(x)) @ T0


def refine(frames: list, intrinsics: Intrinsics, T_cam_lidar: np.ndarray,
           cfg: RefineConfig) -> Refinement:  # fmt: skip
    """Maximise the score from `T_cam_lidar`; apply when it gains `cfg.gain_to_apply`."""
    frames = [f for f in frames if len(f.points_lidar)]
    if not frames:
        raise DatasetError(
            "extrinsic refinement: no station frame shows "
            + ("a scan point" if cfg.method == "mi" else "a depth edge of the scan")
        )
    mi = isinstance(frames[0], MiFrame)
    before = score(frames, intrinsics, T_cam_lidar, bins=cfg.mi_bins)
    refined = _maximise(frames, intrinsics, T_cam_lidar, cfg)
    after = score(frames, intrinsics, refined, bins=cfg.mi_bins)
    rng = np.random.default_rng(cfg.seed)
    twists = []
    for _ in range(cfg.bootstrap):
        picks = [rng.integers(0, len(f.points_lidar), len(f.points_lidar)) for f in frames]
        T_b = _maximise(frames, intrinsics, refined, cfg, picks, fine_only=True)
        twists.append(_twist_between(refined, T_b))
    spread = np.std(np.array(twists), axis=0)
    gain = (after - before) / max(before, 1e-9)
    min_gain = cfg.gain_to_apply
    std_deg = float(np.degrees(spread[3:]).max())
    applied = gain > min_gain and std_deg <= cfg.max_std_deg
    name = "mutual information" if mi else "edge score"
    if applied:
        verdict = "applied"
    elif gain <= min_gain:
        verdict = f"kept the given extrinsic (gain not above {min_gain:.0%})"
    else:
        verdict = (
            f"kept the given extrinsic (bootstrap spread {std_deg:.3f} deg > {cfg.max_std_deg})"
        )
    reason = f"{name} {before:.4f} -> {after:.4f} ({gain:+.1%}), {verdict}"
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
        method="mi" if mi else "edges",
    )


def _twist_between(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """The left twist (rho, phi), camera frame, taking T_a to T_b."""
    return log_se3(T_b @ invert(T_a))
