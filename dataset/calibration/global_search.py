"""The global fallback of the registration: where there is no initial guess, or its result is
rejected, FPFH features + RANSAC from several seeds and voxel sizes propose poses, and (with a
guess) the guess itself is tried again from a wide rotation grid spanning
`GlobalConfig.initial_error_deg`. Each candidate is refined by the coarse-to-fine ICP and
judged; poses beyond the guess's stated error are dropped, and accepted candidates that
disagree make the station ambiguous. In a street whose facades repeat, RANSAC's poses rarely
land near the truth: the wide grid around the guess is what converges there.
"""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from dataset.calibration.config import GlobalConfig, RegistrationConfig
from dataset.calibration.icp import (
    Bound,
    Pyramid,
    coarse_levels,
    coarse_pose,
    crop_around,
    point_cloud,
)
from dataset.calibration.quality import Attempt, attempt
from dataset.calibration.rays import ScanRays
from dataset.errors import AlignmentError
from rig.geometry import rotation_angle_deg, translation_error_m

if TYPE_CHECKING:
    from open3d.geometry import PointCloud
    from open3d.pipelines.registration import Feature


def global_candidates(
    source_lidar: np.ndarray, target: np.ndarray, cfg: GlobalConfig
) -> Iterator[np.ndarray]:
    """FPFH + RANSAC `T_tls_lidar` candidates, one per (voxel size, seed), lazily."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    for voxel in cfg.voxel_sizes_m:
        src, f_src = _features(source_lidar, voxel, cfg)
        tgt, f_tgt = _features(target, voxel, cfg)
        if len(src.points) < 3 or len(tgt.points) < 3:
            continue
        distance = cfg.distance_factor * voxel
        checkers = [
            reg.CorrespondenceCheckerBasedOnEdgeLength(cfg.edge_length_ratio),
            reg.CorrespondenceCheckerBasedOnDistance(distance),
        ]
        for seed in cfg.seeds:
            o3d.utility.random.seed(seed)
            result = reg.registration_ransac_based_on_feature_matching(
                src, tgt, f_src, f_tgt, cfg.mutual_filter, distance,
                reg.TransformationEstimationPointToPoint(False), 3, checkers,
                reg.RANSACConvergenceCriteria(cfg.max_iterations, cfg.confidence),
            )  # fmt: skip
            if result.fitness > 0:
                yield np.asarray(result.transformation)


def _features(points: np.ndarray, voxel: float, cfg: GlobalConfig) -> tuple[PointCloud, Feature]:
    import open3d as o3d

    cloud = point_cloud(points).voxel_down_sample(voxel)
    cloud.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius_factor * voxel, max_nn=30)
    )
    # the stubs make `indices` (the points to describe) required; it defaults to all of them
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(  # type: ignore[call-arg]
        cloud,
        o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_factor * voxel, max_nn=100),
    )
    return cloud, fpfh


def global_attempts(
    pyramid: Pyramid,
    source: np.ndarray,
    scan: ScanRays,
    T0: np.ndarray | None,
    cfg: RegistrationConfig,
) -> list[Attempt]:
    """FPFH + RANSAC candidates (and the guess `T0` = `T_tls_lidar` itself, from a wide grid
    of rotations), each refined by the coarse-to-fine ICP and judged. With a (poor) guess, the
    search is confined to its stated error (`GlobalConfig.initial_error_*`): in a street that
    repeats itself, a far-away stretch can fit as well as the right one."""
    g = cfg.global_
    target = scan.points
    guess = None
    if T0 is not None:
        guess = Bound(T0, g.initial_error_m, g.initial_error_deg, cfg.bound_factor, 1)
        target = crop_around(source, target, T0, g.initial_error_m, g.initial_error_deg, cfg)
        if len(target) < cfg.min_points:
            return []
    levels = coarse_levels(pyramid, target, cfg)
    starts = []
    if guess is not None:
        starts.append(replace(guess, grid=g.guess_rotation_grid))
    for T in global_candidates(source, target, g):
        if guess is None or guess.holds(T):
            error_m, error_deg = g.candidate_error_m, g.candidate_error_deg
            starts.append(Bound(T, error_m, error_deg, cfg.bound_factor, g.rotation_grid))
    attempts: list[Attempt] = []
    for bound in starts:
        with contextlib.suppress(AlignmentError):
            T_coarse = coarse_pose(levels, bound, cfg)
            if any(_same_basin(T_coarse, a.T_tls_lidar, g) for a in attempts):
                continue  # it would converge where that one did, and cannot disagree with it
            a = attempt(pyramid, source, levels, target, bound, scan, cfg, "global", T_coarse)
            if guess is not None and not guess.holds(a.T_tls_lidar):
                a = replace(a, reasons=(*a.reasons, "left the initial error bound"))
            attempts.append(a)
    return _unambiguous(attempts, g)


def _same_basin(T_coarse: np.ndarray, T_refined: np.ndarray, g: GlobalConfig) -> bool:
    return bool(
        translation_error_m(T_coarse, T_refined) <= g.same_basin_m
        and rotation_angle_deg(T_coarse, T_refined) <= g.same_basin_deg
    )


def _unambiguous(attempts: list[Attempt], g: GlobalConfig) -> list[Attempt]:
    """Accepted candidates must agree: two accepted poses far apart mean the scene fits in
    more than one place, and neither can be trusted."""
    good = [a for a in attempts if not a.reasons]
    far = [
        (a, b)
        for a, b in itertools.combinations(good, 2)
        if translation_error_m(a.T_tls_lidar, b.T_tls_lidar) > g.agree_m
        or rotation_angle_deg(a.T_tls_lidar, b.T_tls_lidar) > g.agree_deg
    ]
    if not far:
        return attempts
    a, b = far[0]
    apart_m = translation_error_m(a.T_tls_lidar, b.T_tls_lidar)
    apart_deg = rotation_angle_deg(a.T_tls_lidar, b.T_tls_lidar)
    why = f"ambiguous: accepted global candidates {apart_m:.2f} m / {apart_deg:.2f} deg apart"
    return [replace(x, reasons=(*x.reasons, why)) for x in attempts]
