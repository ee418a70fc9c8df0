"""Coarse-to-fine point-to-plane ICP of the MEMS points (source, lidar frame) to the TLS scan
(target, tls frame), on Open3D: voxel pyramids of both clouds, normals from the k nearest
neighbours oriented towards each cloud's sensor, and Tukey-kernel ICP stages whose k follows
the expected residual at each level.

The coarse stages run on the TLS cropped to what the MEMS points can reach from the start
(`crop_around`), from a small grid of rotations around it (a 10 degree error moves a point at
100 m by 17 m, beyond any single basin of convergence); solutions that leave the start's
stated error (`Bound`) are dropped (a near-square cone also fits a corridor rolled by 90
degrees), and the best by fitness goes on to the fine stages, which run on the TLS near the
coarse-aligned MEMS points only (`near`).

Transforms here are `T_tls_lidar` (Open3D's `T_target_source`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from dataset.calibration.config import IcpStage, RegistrationConfig
from dataset.errors import AlignmentError
from rig.geometry import (
    make_T,
    rotation_angle_deg,
    rotation_from_axis_angle,
    transform_points,
    translation_error_m,
)

if TYPE_CHECKING:  # open3d is imported where it is used: `--help` and the tests stay light
    from open3d.geometry import PointCloud

Pyramid = dict[float, "PointCloud"]  # voxel size (metres) -> the cloud voxel-averaged at it


# --- point clouds ---------------------------------------------------------------------------


def point_cloud(points: np.ndarray) -> PointCloud:
    """An Open3D cloud of points (N, 3), metres."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return cloud


@dataclass(frozen=True)
class Level:
    """One pyramid level: voxel size, source and target clouds (target with normals)."""

    voxel_m: float
    source: PointCloud
    target: PointCloud


def voxel_pyramid(points: np.ndarray, voxels: Sequence[float]) -> Pyramid:
    """Voxel-averaged clouds per voxel size, built fine to coarse (each from the finer one)."""
    clouds, cloud = {}, point_cloud(points)
    for voxel in sorted(set(voxels)):
        cloud = cloud.voxel_down_sample(voxel)
        clouds[voxel] = cloud
    return clouds


def capped(clouds: Pyramid, cap: int | None) -> Pyramid:
    """Each cloud reduced to at most `cap` points, a fixed-seed random subset (reproducible)."""
    out = {}
    for voxel, cloud in clouds.items():
        n = len(cloud.points)
        if cap is not None and n > cap:
            keep = np.sort(np.random.default_rng(0).choice(n, cap, replace=False))
            cloud = cloud.select_by_index(keep.tolist())
        out[voxel] = cloud
    return out


def with_normals(cloud: PointCloud, neighbours: int) -> PointCloud:
    """A copy of `cloud` with normals from its k nearest neighbours, pointing back at the
    origin of its frame: the sensor saw every surface from there (the scanner for the TLS,
    the lidar for the MEMS points)."""
    import open3d as o3d

    out = o3d.geometry.PointCloud(cloud)
    out.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(neighbours))
    out.orient_normals_towards_camera_location(np.zeros(3))
    return out


def pyramid_levels(
    source: Pyramid, target: np.ndarray, stages: Sequence[IcpStage], cfg: RegistrationConfig
) -> dict[float, Level]:
    """Pyramid levels for `stages`: the source's (prebuilt) and the target's, with normals
    where a stage needs them (all but point-to-point on the target, symmetric and generalized
    ICP on the source too)."""
    voxels = [s.voxel_m for s in stages]
    planar = {s.voxel_m for s in stages if s.method != "point_to_point"}
    both = {s.voxel_m for s in stages if s.method in ("symmetric", "generalized")}
    targets = voxel_pyramid(target, voxels)
    k = cfg.normal_neighbours
    return {
        v: Level(
            v,
            with_normals(source[v], k) if v in both else source[v],
            with_normals(t, k) if v in planar else t,
        )
        for v, t in targets.items()
    }


_KEY_BITS = 21  # per axis: +-1e6 voxels, enough for 1 km at 1 mm


def _voxel_keys(points: np.ndarray, size: float) -> np.ndarray:
    k = np.floor(points / size).astype(np.int64) + (1 << (_KEY_BITS - 1))
    return (k[:, 0] << (2 * _KEY_BITS)) | (k[:, 1] << _KEY_BITS) | k[:, 2]


def near(target: np.ndarray, source: np.ndarray, radius_m: float) -> np.ndarray:
    """The target points within about `radius_m` (at least, at most 2 sqrt(3) times that) of a
    source point, by voxel occupancy (vectorised: no tree over a scan of millions of points)."""
    cells = np.floor(source / radius_m).astype(np.int64)
    offsets = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    around = np.unique((cells[:, None, :] + offsets[None]).reshape(-1, 3), axis=0)
    keys = _voxel_keys((around + 0.5) * radius_m, radius_m)
    return target[np.isin(_voxel_keys(target, radius_m), keys)]


# --- ICP stages -----------------------------------------------------------------------------


def _estimation(stage: IcpStage):
    import open3d as o3d

    reg = o3d.pipelines.registration
    if stage.method == "point_to_point":
        return reg.TransformationEstimationPointToPoint()
    kernel = reg.TukeyLoss(k=stage.kernel_k_m) if stage.kernel_k_m else reg.L2Loss()
    if stage.method == "symmetric":
        return reg.TransformationEstimationSymmetric(kernel)
    if stage.method == "generalized":
        return reg.TransformationEstimationForGeneralizedICP(1e-3, kernel)
    return reg.TransformationEstimationPointToPlane(kernel)


def icp_stage(
    level: Level, stage: IcpStage, T_tls_lidar: np.ndarray, iterations: int | None = None
) -> np.ndarray:
    """One ICP stage from `T_tls_lidar` (4, 4): the `T_tls_lidar` it ends at."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    criteria = reg.ICPConvergenceCriteria(1e-7, 1e-7, iterations or stage.max_iterations)
    run = {
        "symmetric": reg.registration_symmetric_icp,
        "generalized": reg.registration_generalized_icp,
    }.get(stage.method, reg.registration_icp)
    result = run(
        level.source, level.target, stage.max_distance_m, T_tls_lidar, _estimation(stage), criteria
    )
    return np.asarray(result.transformation)


def _run_stages(
    levels: dict[float, Level], stages: Sequence[IcpStage], T_tls_lidar: np.ndarray
) -> np.ndarray:
    T = np.asarray(T_tls_lidar, dtype=np.float64)
    for stage in stages:
        level = levels[stage.voxel_m]
        if len(level.source.points) < 3 or len(level.target.points) < 3:
            raise AlignmentError(f"ICP stage at {stage.voxel_m} m voxels has too few points")
        T = icp_stage(level, stage, T)
    return T


def split_stages(cfg: RegistrationConfig) -> tuple[tuple[IcpStage, ...], tuple[IcpStage, ...]]:
    """Stages on the broad crop, and those on the tight crop near the source (coarse-aligned)."""
    n = next(
        (i for i, s in enumerate(cfg.stages) if s.max_distance_m <= cfg.tight_crop_below_m),
        len(cfg.stages),
    )
    return cfg.stages[:n], cfg.stages[n:]


def coarse_levels(
    source: Pyramid, broad: np.ndarray, cfg: RegistrationConfig
) -> dict[float, Level]:
    """The levels of the coarse stages on the broad crop of the TLS (none without such stages)."""
    coarse, _ = split_stages(cfg)
    return pyramid_levels(source, broad, coarse, cfg) if coarse else {}


# --- coarse to fine -------------------------------------------------------------------------


@dataclass(frozen=True)
class Bound:
    """Where a solution from a starting pose may end: within error_m and error_deg of it."""

    T0: np.ndarray  # T_tls_lidar
    error_m: float
    error_deg: float
    factor: float
    grid: int  # rotations tried per axis around T0 (see RegistrationConfig.rotation_grid)

    def holds(self, T: np.ndarray) -> bool:
        return bool(
            translation_error_m(T, self.T0) <= self.factor * self.error_m + 0.5
            and rotation_angle_deg(T, self.T0) <= self.factor * self.error_deg + 1.0
        )


def _rotation_grid(n: int, step_deg: float) -> np.ndarray:
    """(n^3, 3, 3) rotations: a grid of rotation vectors, the identity first."""
    ticks = (np.arange(n) - (n - 1) / 2) * np.radians(step_deg)
    vecs = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3)
    vecs = vecs[np.argsort(np.linalg.norm(vecs, axis=1), kind="stable")]
    return rotation_from_axis_angle(vecs)


def _coarse(
    broad_levels: dict[float, Level],
    coarse: Sequence[IcpStage],
    bound: Bound,
    cfg: RegistrationConfig,
) -> np.ndarray:
    """The coarse stages from each rotation of the grid around bound.T0 (rotating the MEMS
    points about the lidar origin): all but the last coarse stage run per rotation, the best
    result by fitness among those that stay in the bound (or the one from bound.T0 itself
    when none does: the verdict then says so) goes through the last coarse stage."""
    import open3d as o3d

    if not coarse:
        return bound.T0
    per_start, rest = (coarse[:-1], coarse[-1:]) if len(coarse) > 1 else (coarse, ())
    level = broad_levels[per_start[-1].voxel_m]
    best, best_fitness, first = None, -1.0, None
    for R in _rotation_grid(bound.grid, cfg.rotation_grid_spread * bound.error_deg):
        T = _run_stages(broad_levels, per_start, bound.T0 @ make_T(R))
        first = T if first is None else first
        if not bound.holds(T):
            continue
        fitness = o3d.pipelines.registration.evaluate_registration(
            level.source, level.target, level.voxel_m, T
        ).fitness
        if fitness > best_fitness:
            best, best_fitness = T, fitness
    start = best if best is not None else first
    assert start is not None  # the grid holds at least the identity
    return _run_stages(broad_levels, rest, start)


def coarse_pose(
    broad_levels: dict[float, Level], bound: Bound, cfg: RegistrationConfig
) -> np.ndarray:
    """The coarse stages from bound.T0 (`T_tls_lidar`) on the broad crop (from a grid of
    rotations): where the fine stages start."""
    coarse, _ = split_stages(cfg)
    return _coarse(broad_levels, coarse, bound, cfg)


def coarse_to_fine(
    source: Pyramid,
    broad_levels: dict[float, Level],
    broad: np.ndarray,
    bound: Bound,
    cfg: RegistrationConfig,
    T_coarse: np.ndarray | None = None,
) -> tuple[np.ndarray, dict[float, Level]]:
    """All ICP stages from bound.T0 (`T_tls_lidar`): the coarse ones on the broad crop (from a
    grid of rotations; skipped when their result `T_coarse` is given), the fine ones on the
    TLS near the coarse-aligned MEMS points. Returns (T_tls_lidar, the fine levels)."""
    _, fine = split_stages(cfg)
    T = coarse_pose(broad_levels, bound, cfg) if T_coarse is None else T_coarse
    if not fine:
        return T, broad_levels
    radius = cfg.tight_crop_factor * fine[0].max_distance_m
    src = transform_points(T, np.asarray(source[max(source)].points))
    # a box first (cheap on a 10 M-point scan), then the voxel test on what is left
    lo, hi = src.min(axis=0) - radius, src.max(axis=0) + radius
    boxed = broad[np.all((broad >= lo) & (broad <= hi), axis=1)]
    tight = near(boxed, src, radius)
    if len(tight) < cfg.min_points:
        tight = broad  # the coarse stages slid off (a degenerate scene): judge it on all
    fine_levels = pyramid_levels(source, tight, fine, cfg)
    return _run_stages(fine_levels, fine, T), fine_levels


# --- cropping -------------------------------------------------------------------------------


def crop_box(
    target: np.ndarray, source_lidar: np.ndarray, T_tls_lidar: np.ndarray, margin_m: float
) -> np.ndarray:
    """The TLS points inside the source's bounding box (tls frame) grown by `margin_m`."""
    corners = transform_points(T_tls_lidar, source_lidar)
    lo, hi = corners.min(axis=0) - margin_m, corners.max(axis=0) + margin_m
    inside = np.all((target >= lo) & (target <= hi), axis=1)
    return target[inside]


def crop_margin(
    source_lidar: np.ndarray, error_m: float, error_deg: float, search_m: float
) -> float:
    """How far the true overlap can lie outside the guessed one: the translation error, the
    rotation error times the farthest range (99th percentile: a few spurious far echoes must
    not blow the crop up), and the widest correspondence search."""
    reach = float(np.percentile(np.linalg.norm(source_lidar, axis=1), 99.0))
    return error_m + reach * math.sin(math.radians(error_deg)) + search_m


def crop_around(
    source_lidar: np.ndarray,
    target: np.ndarray,
    T_tls_lidar: np.ndarray,
    error_m: float,
    error_deg: float,
    cfg: RegistrationConfig,
) -> np.ndarray:
    """The TLS points the source can reach from a start `T_tls_lidar` that is wrong by up to
    `error_m` and `error_deg` (`crop_margin` around the source's box, `crop_box`)."""
    margin = crop_margin(source_lidar, error_m, error_deg, cfg.stages[0].max_distance_m)
    return crop_box(target, source_lidar, T_tls_lidar, margin)
