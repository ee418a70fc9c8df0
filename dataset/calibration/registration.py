"""MEMS-to-TLS registration: the accumulated MEMS sweep (source, lidar frame) aligned to the
terrestrial scan (target, tls frame), and the figures that say whether to trust the result.

Steps (`align`):
  0. the MEMS scene's own conditioning (its normals alone): a flat wall is rejected before any
     ICP, whose point-to-plane steps are unconstrained (and diverge) along its free directions;
  1. crop the TLS to the region the MEMS points can reach from the initial guess;
  2. coarse-to-fine point-to-plane ICP from the guess, and where that is rejected from a grid
     of rotations around it (`dataset.calibration.icp`);
  3. quality: what the scan's rays say about the aligned points, inlier RMSE against both
     sensors' noise, conditioning, settling, and the verdict on them
     (`dataset.calibration.quality`);
  4. where there is no initial guess or its result is rejected, the global fallback
     (`dataset.calibration.global_search`); the best candidate wins.

Open3D works with `T_target_source` = `T_tls_lidar`; results carry `T_lidar_tls` (maps tls
points into the lidar frame, the calibration's convention, see `rig.geometry`).
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, replace

import numpy as np

from dataset.calibration.config import RegistrationConfig, RegistrationMethod
from dataset.calibration.global_search import global_attempts
from dataset.calibration.icp import Bound, capped, coarse_levels, crop_around, voxel_pyramid
from dataset.calibration.quality import (
    Attempt,
    Quality,
    attempt,
    bounded,
    no_quality,
    scene_conditioning,
)
from dataset.calibration.rays import ScanRays
from dataset.errors import AlignmentError
from rig.geometry import as_transform, invert


@dataclass(frozen=True)
class Alignment:
    """The outcome of `align` for one station.

    T_lidar_tls: (4, 4) maps tls points into the lidar frame (meaningful only when accepted).
    method: "initial" (ICP from the given guess), "global" (FPFH + RANSAC, then ICP) or "none"
    (no registration was tried or none matched). reasons: why it was rejected (empty when
    accepted). candidates: the starts refined and judged.
    """

    T_lidar_tls: np.ndarray
    quality: Quality
    accepted: bool
    reasons: tuple[str, ...]
    method: RegistrationMethod
    candidates: int
    seconds: float

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons) if self.reasons else "all checks passed"


def align(
    source_lidar: np.ndarray,
    target_tls: np.ndarray,
    T_lidar_tls_init: np.ndarray | None,
    cfg: RegistrationConfig | None = None,
) -> Alignment:
    """Register the MEMS points to the TLS points.

    source_lidar: (N, 3) metres, lidar frame (the accumulated MEMS sweep).
    target_tls: (M, 3) metres, tls frame (the terrestrial scan).
    T_lidar_tls_init: (4, 4) initial guess, or None (then global registration only).
    """
    import open3d as o3d

    cfg = cfg or RegistrationConfig()
    # Open3D logs warnings (e.g. few RANSAC correspondences) to the console; our figures say it
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        return _align(source_lidar, target_tls, T_lidar_tls_init, cfg)


def _align(
    source_lidar: np.ndarray,
    target_tls: np.ndarray,
    T_lidar_tls_init: np.ndarray | None,
    cfg: RegistrationConfig,
) -> Alignment:
    start = time.perf_counter()
    source = _valid(source_lidar, "MEMS source", cfg.min_points)
    target = _valid(target_tls, "TLS target", cfg.min_points)
    pyramid = capped(voxel_pyramid(source, [s.voxel_m for s in cfg.stages]), cfg.max_source_points)

    def rejected(quality: Quality, reason: str) -> Alignment:
        T = np.eye(4) if T_lidar_tls_init is None else np.asarray(T_lidar_tls_init)
        return Alignment(T, quality, False, (reason,), "none", 0, time.perf_counter() - start)

    scene = scene_conditioning(pyramid, cfg)
    if scene.ratio < cfg.quality.min_condition:
        # no registration can be trusted on such a scene: say so rather than guess
        return rejected(
            replace(no_quality(len(source)), conditioning=scene),
            f"degenerate geometry: the MEMS scene's condition {scene.ratio:.2e} < "
            f"{cfg.quality.min_condition:.0e} (weak: {scene.weak})",
        )
    scan = ScanRays.of(target)
    T0 = None
    if T_lidar_tls_init is not None:
        T0 = invert(as_transform(T_lidar_tls_init, "T_lidar_tls_init"))
    attempts: list[Attempt] = []
    if T0 is not None and cfg.fallback != "always":
        broad = crop_around(source, target, T0, cfg.initial_error_m, cfg.initial_error_deg, cfg)
        if len(broad) >= cfg.min_points:
            # the guess alone first (most guesses are good enough); the grid of rotations
            # around it only when that is rejected
            levels = coarse_levels(pyramid, broad, cfg)
            for grid in dict.fromkeys((1, cfg.rotation_grid)):
                bound = Bound(
                    T0, cfg.initial_error_m, cfg.initial_error_deg, cfg.bound_factor, grid
                )
                with contextlib.suppress(AlignmentError):
                    attempts.append(
                        attempt(pyramid, source, levels, broad, bound, scan, cfg, "initial")
                    )
                if attempts and not attempts[-1].reasons:
                    break
    if cfg.fallback != "never" and not any(not a.reasons for a in attempts):
        attempts += global_attempts(pyramid, source, scan, T0, cfg)
    if not attempts:
        where = "around the initial guess" if T0 is not None else "anywhere"
        return rejected(
            no_quality(len(source)),
            f"no overlap: no pose matches the MEMS points to the TLS scan {where}",
        )
    best = max(attempts, key=Attempt.score)
    if not best.reasons:
        best = bounded(best, scan, cfg)
    return Alignment(
        T_lidar_tls=invert(best.T_tls_lidar),
        quality=best.quality,
        accepted=not best.reasons,
        reasons=best.reasons,
        method=best.method,
        candidates=len(attempts),
        seconds=time.perf_counter() - start,
    )


def _valid(points: np.ndarray, what: str, min_points: int) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise AlignmentError(f"{what}: expected points (N, 3), got shape {points.shape}")
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        points = points[finite]
    if len(points) < min_points:
        raise AlignmentError(f"{what}: {len(points)} points, at least {min_points} are needed")
    return points
