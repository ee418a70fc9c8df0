"""MEMS-to-TLS registration: the accumulated MEMS sweep (SOURCE, lidar frame) aligned to the
terrestrial scan (TARGET, tls frame), and the figures that say whether to trust the result.

Steps (`align`):
  0. the MEMS scene's own conditioning (its normals alone): a flat wall is rejected before any
     ICP, whose point-to-plane steps are unconstrained (and diverge) along its free directions;
  1. crop the TLS to the region the MEMS points can reach from the initial guess;
  2. coarse-to-fine point-to-plane ICP (Open3D) with a Tukey kernel whose k follows the
     expected residual at each level; TLS normals (k nearest neighbours) oriented towards the
     scanner (the origin of the tls frame). The coarse levels start from a small grid of
     rotations around the guess (a 10 degree error moves a point at 100 m by 17 m, beyond any
     single basin of convergence); solutions that leave the stated initial error are dropped
     (a near-square cone also fits a corridor rolled by 90 degrees), the best by fitness goes
     on to the fine levels, which run on the TLS near the coarse-aligned MEMS points only;
  3. quality: fitness, point-to-plane inlier RMSE, overlap, and the conditioning of the
     point-to-plane system at the solution (a flat wall leaves directions unconstrained);
  4. where there is no initial guess or its result is rejected, the global fallback: FPFH
     features + RANSAC from several seeds and voxel sizes, and (with a guess) the guess itself
     again from a wide rotation grid spanning `global.initial_error_deg`; each candidate is
     refined by step 2 and judged, poses beyond the guess's stated error are dropped, and
     accepted candidates that disagree make the station ambiguous (rejected). On the
     simulated streets RANSAC's poses rarely land near the truth (the facades repeat); the
     wide grid around the guess is what converges from 10 m / 30 degrees there.

Open3D returns `T_target_source` = `T_tls_lidar`; results carry `T_lidar_tls` (maps tls points
into the lidar frame, the calibration's convention, see `rig.geometry`).
"""

from __future__ import annotations

import contextlib
import itertools
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from dataset.errors import AlignmentError
from rig.geometry import (
    as_transform,
    invert,
    make_T,
    rotation_angle_deg,
    rotation_from_axis_angle,
    transform_points,
    translation_error_m,
)

_STRICT = ConfigDict(extra="forbid", frozen=True)


# --- configuration --------------------------------------------------------------------------


class IcpStage(BaseModel):
    """One level of the coarse-to-fine ICP. Lengths in metres."""

    model_config = _STRICT

    voxel_m: float = Field(gt=0)  # both clouds voxel-averaged at this size
    max_distance_m: float = Field(gt=0)  # correspondence search radius
    method: Literal["point_to_point", "point_to_plane", "symmetric", "generalized"] = (
        "point_to_plane"
    )
    kernel_k_m: float | None = Field(default=None, gt=0)  # Tukey k (not point_to_point)
    max_iterations: int = Field(default=40, ge=1)


def _stage(voxel, distance, method, k, iterations) -> IcpStage:
    return IcpStage(voxel_m=voxel, max_distance_m=distance, method=method, kernel_k_m=k,
                    max_iterations=iterations)  # fmt: skip


DEFAULT_STAGES: tuple[IcpStage, ...] = (
    # coarse, on the broad crop: Tukey k = half the search radius
    _stage(2.0, 8.0, "point_to_plane", 4.0, 30),
    _stage(1.0, 4.0, "point_to_plane", 2.0, 30),
    _stage(0.5, 2.0, "point_to_plane", 1.0, 30),
    # fine, on the TLS near the MEMS points
    _stage(0.25, 1.0, "point_to_plane", 0.25, 30),
    _stage(0.12, 0.5, "point_to_plane", 0.12, 30),
    # last: k = 2 x the combined noise (2 cm MEMS, 5 mm TLS) ~ 4 cm (6 cm let mixed edge
    # correspondences bias a demo station by 5 mm, 3 cm loses rotation precision); a short
    # search radius keeps each MEMS point on the TLS surface it belongs to
    _stage(0.05, 0.15, "point_to_plane", 0.04, 60),
)


class GlobalConfig(BaseModel):
    """FPFH + RANSAC global registration, the fallback."""

    model_config = _STRICT

    voxel_sizes_m: tuple[float, ...] = (1.0, 0.6)
    seeds: tuple[int, ...] = (0, 1, 2)
    fpfh_radius_factor: float = Field(default=5.0, gt=0)  # x voxel
    normal_radius_factor: float = Field(default=2.0, gt=0)  # x voxel
    distance_factor: float = Field(default=1.5, gt=0)  # RANSAC inlier distance, x voxel
    edge_length_ratio: float = Field(default=0.9, gt=0, lt=1)
    max_iterations: int = Field(default=100_000, ge=1)
    confidence: float = Field(default=0.9999, gt=0, lt=1)
    mutual_filter: bool = True
    # how wrong a guess may be when it falls back here: the TLS is cropped to this around it,
    # and RANSAC poses beyond it are dropped
    initial_error_m: float = Field(default=10.0, ge=0)
    initial_error_deg: float = Field(default=30.0, ge=0, lt=90)
    # a RANSAC pose is trusted to this much when refining it (as initial_error_* for a guess),
    # with this many rotations per axis around it
    candidate_error_m: float = Field(default=2.0, ge=0)
    candidate_error_deg: float = Field(default=10.0, ge=0, lt=90)
    rotation_grid: int = Field(default=1, ge=1)
    # with a guess, it is also a candidate: refined from a wide grid of rotations around it
    # (spaced by RegistrationConfig.rotation_grid_spread x initial_error_deg)
    guess_rotation_grid: int = Field(default=3, ge=1)
    # accepted candidates farther apart than this make the station ambiguous
    agree_m: float = Field(default=0.05, gt=0)
    agree_deg: float = Field(default=0.1, gt=0)


class QualityThresholds(BaseModel):
    """What an accepted station must show. Lengths in metres."""

    model_config = _STRICT

    # fitness: MEMS points (last-level voxels) with a TLS point within fitness_distance_m; the
    # distance is longer than the last ICP stage's so a sparse scan still scores fairly
    min_fitness: float = Field(default=0.4, ge=0, le=1)
    fitness_distance_m: float = Field(default=0.5, gt=0)
    max_inlier_rmse_m: float = Field(default=0.05, gt=0)
    min_overlap: float = Field(default=0.3, ge=0, le=1)
    overlap_voxel_m: float = Field(default=1.0, gt=0)
    overlap_distance_m: float = Field(default=0.3, gt=0)
    overlap_angle_deg: float = Field(default=0.5, ge=0, lt=10)  # + range x tan(this)
    # smallest / largest eigenvalue of the point-to-plane normal matrix, rotations scaled by
    # condition_length_m: 5 mm per 0.01 degree (the accuracy asked), so that a step of one
    # tolerance costs alike in every direction
    min_condition: float = Field(default=1e-4, gt=0, lt=1)
    condition_length_m: float = Field(default=28.65, gt=0)
    # the last stage, rerun from its own result, must move less than this (converged)
    settle_m: float = Field(default=0.001, gt=0)
    settle_deg: float = Field(default=0.002, gt=0)


class RegistrationConfig(BaseModel):
    """Everything `align` needs; the defaults are tuned for a Tele-15 against a VZ-2000 scan."""

    model_config = _STRICT

    stages: tuple[IcpStage, ...] = DEFAULT_STAGES
    # TLS normals from the k nearest neighbours at each level: k neighbours adapt to the
    # scan's density (a fixed radius holds too few points far from the scanner)
    normal_neighbours: int = Field(default=20, ge=3)
    # how wrong the initial guess may be: it sizes the crop, the rotation grid and the bound
    # a solution from the guess must stay within (bound_factor x these)
    initial_error_m: float = Field(default=2.0, ge=0)
    initial_error_deg: float = Field(default=10.0, ge=0, lt=90)
    bound_factor: float = Field(default=1.5, ge=1)
    # rotations tried around the guess: a (n x n x n) grid of rotation vectors about the lidar
    # axes, spaced by spread x initial_error_deg (n = 1: the guess alone)
    rotation_grid: int = Field(default=3, ge=1)
    rotation_grid_spread: float = Field(default=0.6, gt=0, le=1)
    # stages searching within this distance run on the TLS near the coarse-aligned MEMS
    # points only (tight_crop_factor x their first search distance), which keeps a 10 M-point
    # scan fast
    tight_crop_below_m: float = Field(default=1.5, gt=0)
    tight_crop_factor: float = Field(default=2.0, ge=1)
    fallback: Literal["auto", "always", "never"] = "auto"
    global_: GlobalConfig = Field(default_factory=GlobalConfig, alias="global")
    quality: QualityThresholds = Field(default_factory=QualityThresholds)
    min_points: int = Field(default=200, ge=10)
    # the MEMS scene's own conditioning is checked on its normals at this voxel size
    scene_voxel_m: float = Field(default=0.25, gt=0)
    # MEMS points per pyramid level at most (an even random subset beyond): an accumulated
    # static window holds far more points than the TLS has near them at the fine levels, and
    # ICP's cost grows with the source while its precision stops improving long before
    max_source_points: int | None = Field(default=100_000, ge=1000)

    @model_validator(mode="after")
    def _coarse_to_fine(self) -> RegistrationConfig:
        if not self.stages:
            raise ValueError("stages: at least one ICP stage is needed")
        distances = [s.max_distance_m for s in self.stages]
        if any(b > a for a, b in itertools.pairwise(distances)):
            raise ValueError(
                f"stages: max_distance_m must not grow from stage to stage, got {distances}"
            )
        if self.stages[-1].method != "point_to_plane":
            raise ValueError("stages: the last stage must be point_to_plane")
        if self.stages[-1].max_distance_m > self.tight_crop_below_m:
            raise ValueError("stages: the last stage must search within tight_crop_below_m")
        return self


# --- results --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Conditioning:
    """The point-to-plane normal matrix H = J^T W J at the solution, about the MEMS points'
    centroid and the lidar axes, with rotations (radians) scaled by a length L (metres) so that
    translation and rotation compare: one unit is L metres of translation or one radian.

    eigenvalues: (6,) ascending. ratio: smallest / largest. weak: the least constrained
    direction in words. std_translation_m / std_rotation_deg: (3,) one-sigma statistical
    precision about the lidar axes, sigma^2 H^-1 (noise only; optimistic, biases not included).
    """

    eigenvalues: np.ndarray
    ratio: float
    weak_vector: np.ndarray
    weak: str
    std_translation_m: np.ndarray
    std_rotation_deg: np.ndarray


@dataclass(frozen=True)
class Quality:
    """fitness: fraction of last-level MEMS points with a TLS point within the fitness distance.
    inlier_rmse_m: RMS point-to-plane residual of the last stage's correspondences. overlap: fraction of the MEMS
    cloud's occupied voxels holding a point with a TLS neighbour within the overlap distance.
    residuals_m: (K,) signed point-to-plane residuals of the last-stage inliers."""

    fitness: float
    inlier_rmse_m: float
    overlap: float
    conditioning: Conditioning
    settled_m: float
    settled_deg: float
    n_source: int
    n_target: int
    residuals_m: np.ndarray = field(repr=False)


@dataclass(frozen=True)
class Alignment:
    """The outcome of `align` for one station.

    T_lidar_tls: (4, 4) maps tls points into the lidar frame (meaningful only when accepted).
    method: "initial" (ICP from the given guess) or "global" (FPFH + RANSAC, then ICP).
    reasons: why it was rejected (empty when accepted).
    """

    T_lidar_tls: np.ndarray
    quality: Quality
    accepted: bool
    reasons: tuple[str, ...]
    method: str
    candidates: int
    seconds: float

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons) if self.reasons else "all checks passed"


# --- point clouds ---------------------------------------------------------------------------


def _cloud(points: np.ndarray):
    import open3d as o3d

    cloud = o3d.geometry.PointCloud()
    cloud.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return cloud


@dataclass(frozen=True)
class _Level:
    """One pyramid level: voxel size, source and target clouds (target with normals)."""

    voxel_m: float
    source: object
    target: object


def _voxel_chain(points: np.ndarray, voxels) -> dict[float, object]:
    """Voxel-averaged clouds per voxel size, built fine to coarse (each from the finer one)."""
    clouds, cloud = {}, _cloud(points)
    for voxel in sorted(set(voxels)):
        cloud = cloud.voxel_down_sample(voxel)
        clouds[voxel] = cloud
    return clouds


def _capped(clouds: dict[float, object], cap: int | None) -> dict[float, object]:
    """Each cloud reduced to at most `cap` points, a fixed-seed random subset (reproducible)."""
    out = {}
    for voxel, cloud in clouds.items():
        n = len(cloud.points)
        if cap is not None and n > cap:
            keep = np.sort(np.random.default_rng(0).choice(n, cap, replace=False))
            cloud = cloud.select_by_index(keep.tolist())
        out[voxel] = cloud
    return out


def _with_normals(cloud, voxel: float, cfg: RegistrationConfig):
    import open3d as o3d

    out = o3d.geometry.PointCloud(cloud)
    out.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.normal_neighbours))
    # the scanner saw every surface from the tls origin: normals point back at it
    out.orient_normals_towards_camera_location(np.zeros(3))
    return out


def _levels(
    source: dict, target: np.ndarray, stages, cfg: RegistrationConfig
) -> dict[float, _Level]:
    """Pyramid levels for `stages`: the source's (prebuilt) and the target's, with normals
    where a stage needs them (all but point-to-point on the target, symmetric and generalized
    ICP on the source too)."""
    voxels = [s.voxel_m for s in stages]
    planar = {s.voxel_m for s in stages if s.method != "point_to_point"}
    both = {s.voxel_m for s in stages if s.method in ("symmetric", "generalized")}
    targets = _voxel_chain(target, voxels)
    return {
        v: _Level(
            v,
            _source_normals(source[v], cfg) if v in both else source[v],
            _with_normals(t, v, cfg) if v in planar else t,
        )
        for v, t in targets.items()
    }


def _source_normals(cloud, cfg: RegistrationConfig):
    import open3d as o3d

    out = o3d.geometry.PointCloud(cloud)
    out.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(cfg.normal_neighbours))
    out.orient_normals_towards_camera_location(np.zeros(3))  # the lidar origin
    return out


_KEY_BITS = 21  # per axis: +-1e6 voxels, enough for 1 km at 1 mm


def _voxel_keys(points: np.ndarray, size: float) -> np.ndarray:
    k = np.floor(points / size).astype(np.int64) + (1 << (_KEY_BITS - 1))
    return (k[:, 0] << (2 * _KEY_BITS)) | (k[:, 1] << _KEY_BITS) | k[:, 2]


def near(target: np.ndarray, source: np.ndarray, radius_m: float) -> np.ndarray:
    """The target points within about `radius_m` (at least, at most 2 sqrt(3) times that) of a
    source point, by voxel occupancy: vectorised, ~1 s per 10 M target points."""
    cells = np.floor(source / radius_m).astype(np.int64)
    offsets = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    around = np.unique((cells[:, None, :] + offsets[None]).reshape(-1, 3), axis=0)
    keys = _voxel_keys((around + 0.5) * radius_m, radius_m)
    return target[np.isin(_voxel_keys(target, radius_m), keys)]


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


def _icp_stage(level: _Level, stage: IcpStage, T_tls_lidar: np.ndarray, iterations=None):
    import open3d as o3d

    reg = o3d.pipelines.registration
    criteria = reg.ICPConvergenceCriteria(1e-7, 1e-7, iterations or stage.max_iterations)
    run = {
        "symmetric": reg.registration_symmetric_icp,
        "generalized": reg.registration_generalized_icp,
    }.get(stage.method, reg.registration_icp)
    return run(
        level.source, level.target, stage.max_distance_m, T_tls_lidar, _estimation(stage), criteria
    )


def _run_stages(levels: dict, stages, T_tls_lidar: np.ndarray) -> np.ndarray:
    T = np.asarray(T_tls_lidar, dtype=np.float64)
    for stage in stages:
        level = levels[stage.voxel_m]
        if len(level.source.points) < 3 or len(level.target.points) < 3:
            raise AlignmentError(f"ICP stage at {stage.voxel_m} m voxels has too few points")
        T = np.asarray(_icp_stage(level, stage, T).transformation)
    return T


def _split(cfg: RegistrationConfig):
    """Stages on the broad crop, and those on the tight crop near the source (coarse-aligned)."""
    n = next(
        (i for i, s in enumerate(cfg.stages) if s.max_distance_m <= cfg.tight_crop_below_m),
        len(cfg.stages),
    )
    return cfg.stages[:n], cfg.stages[n:]


@dataclass(frozen=True)
class _Bound:
    """Where a solution from a starting pose may end: within error_m and error_deg of it."""

    T0: np.ndarray  # T_tls_lidar
    error_m: float
    error_deg: float
    factor: float
    grid: int  # rotations tried per axis around T0 (see RegistrationConfig.rotation_grid)

    def holds(self, T: np.ndarray) -> bool:
        return (
            translation_error_m(T, self.T0) <= self.factor * self.error_m + 0.5
            and rotation_angle_deg(T, self.T0) <= self.factor * self.error_deg + 1.0
        )


def _rotation_grid(n: int, step_deg: float) -> np.ndarray:
    """(n^3, 3, 3) rotations: a grid of rotation vectors, the identity first."""
    ticks = (np.arange(n) - (n - 1) / 2) * np.radians(step_deg)
    vecs = np.stack(np.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).reshape(-1, 3)
    vecs = vecs[np.argsort(np.linalg.norm(vecs, axis=1), kind="stable")]
    return rotation_from_axis_angle(vecs)


def _coarse(broad_levels: dict, coarse, bound: _Bound, cfg: RegistrationConfig) -> np.ndarray:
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
    return _run_stages(broad_levels, rest, first if best is None else best)


def coarse_to_fine(source: dict, broad_levels: dict, broad: np.ndarray, bound: _Bound, cfg):
    """All ICP stages from bound.T0 (`T_tls_lidar`): the coarse ones on the broad crop (from a
    grid of rotations), the fine ones on the TLS near the coarse-aligned MEMS points.
    Returns (T_tls_lidar, the fine levels)."""
    coarse, fine = _split(cfg)
    T = _coarse(broad_levels, coarse, bound, cfg)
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
    fine_levels = _levels(source, tight, fine, cfg)
    return _run_stages(fine_levels, fine, T), fine_levels


# --- quality --------------------------------------------------------------------------------


def _correspondences(tree, level: _Level, T_tls_lidar: np.ndarray, max_distance: float):
    """Last-level inliers: source points in the tls frame, target points and normals."""
    src = transform_points(T_tls_lidar, np.asarray(level.source.points))
    d, idx = tree.query(src, k=1, distance_upper_bound=max_distance, workers=-1)
    ok = np.isfinite(d)
    tgt = np.asarray(level.target.points)
    return src[ok], tgt[idx[ok]], np.asarray(level.target.normals)[idx[ok]], ok.size


def _tukey_weights(r: np.ndarray, k: float | None) -> np.ndarray:
    if not k:
        return np.ones_like(r)
    return np.where(np.abs(r) < k, (1.0 - (r / k) ** 2) ** 2, 0.0)


def conditioning(p_tls, normals, residuals, weights, R_lidar_tls, length_m: float) -> Conditioning:
    """Conditioning of the point-to-plane system at p (tls frame), expressed about the lidar axes.

    Residual r = n . (p - q); a small motion (t, w) about the centroid c changes it by
    n . t + ((p - c) x n) . w: one Jacobian row [n, (p - c) x n]. Rotations are scaled by
    `length_m` (see `Conditioning`).
    """
    c = np.average(p_tls, axis=0, weights=weights)
    arm = p_tls - c
    L = float(length_m)
    J = np.hstack([normals, np.cross(arm, normals)])
    R6 = np.zeros((6, 6))
    R6[:3, :3] = R6[3:, 3:] = R_lidar_tls  # tls-frame motion -> lidar axes
    J = J @ R6.T
    H = (J * weights[:, None]).T @ J
    scale = np.diag([1.0, 1.0, 1.0, 1.0 / L, 1.0 / L, 1.0 / L])
    Hn = scale @ H @ scale
    values, vectors = np.linalg.eigh(Hn)
    ratio = float(max(values[0], 0.0) / values[-1]) if values[-1] > 0 else 0.0
    weak_vector = vectors[:, 0] * np.sign(vectors[np.argmax(np.abs(vectors[:, 0])), 0])
    dof = max(float(weights.sum()) - 6.0, 1.0)
    sigma2 = float(np.sum(weights * residuals**2) / dof)
    cov = sigma2 * np.linalg.pinv(H)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return Conditioning(
        eigenvalues=values,
        ratio=ratio,
        weak_vector=weak_vector,
        weak=_describe(weak_vector),
        std_translation_m=std[:3],
        std_rotation_deg=np.degrees(std[3:]),
    )


def _describe(v: np.ndarray) -> str:
    """A 6-vector (translation, length-scaled rotation) in words, about the lidar axes."""
    t, w = v[:3], v[3:]
    part, axis = (
        ("translation along", t)
        if np.linalg.norm(t) >= np.linalg.norm(w)
        else ("rotation about", w)
    )
    axis = axis / np.linalg.norm(axis)
    return f"{part} lidar ({axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f})"


def overlap(
    source_lidar: np.ndarray, tree, T_tls_lidar, voxel_m: float, distance_m: float, angle_deg: float
) -> float:
    """Fraction of the source's occupied `voxel_m` voxels holding a point with a TLS neighbour
    within `distance_m + range * tan(angle_deg)` (a scanner samples by angle: far surfaces are
    sparser); independent of how densely the MEMS sampled each region.

    tree: a scipy cKDTree over the TLS points (tls frame).
    """
    src = np.asarray(_cloud(source_lidar).voxel_down_sample(distance_m / 2).points)
    if len(src) == 0:
        return 0.0
    reach = distance_m + np.linalg.norm(src, axis=1) * math.tan(math.radians(angle_deg))
    pts = transform_points(T_tls_lidar, src)
    d, _ = tree.query(pts, k=1, distance_upper_bound=float(reach.max()), workers=-1)
    keys = np.floor(pts / voxel_m).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    covered = np.zeros(int(inverse.max()) + 1, dtype=bool)
    np.logical_or.at(covered, inverse.ravel(), d <= reach)
    return float(covered.mean())


def _settle(level: _Level, stage: IcpStage, T_tls_lidar: np.ndarray) -> tuple[float, float]:
    """How far (m, deg) five more iterations of the last stage move the solution."""
    T2 = np.asarray(_icp_stage(level, stage, T_tls_lidar, iterations=5).transformation)
    delta = invert(T_tls_lidar) @ T2
    cos = np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(delta[:3, 3])), float(np.degrees(np.arccos(cos)))


def evaluate(levels: dict, stages, T_tls_lidar, source_lidar, cfg: RegistrationConfig) -> Quality:
    """Quality figures at a solution (see `Quality`), including the settle check."""
    from scipy.spatial import cKDTree

    last = stages[-1]
    level = levels[last.voxel_m]
    tree = cKDTree(np.asarray(level.target.points))
    settled_m, settled_deg = _settle(level, last, T_tls_lidar)
    t = cfg.quality
    near_p, _, _, n_source = _correspondences(tree, level, T_tls_lidar, t.fitness_distance_m)
    p, q, n, _ = _correspondences(tree, level, T_tls_lidar, last.max_distance_m)
    residuals = np.sum((p - q) * n, axis=1)
    weights = _tukey_weights(residuals, last.kernel_k_m)
    if weights.sum() < 6:
        cond, rmse = _no_conditioning(), float("inf")
    else:
        R_lidar_tls = invert(T_tls_lidar)[:3, :3]
        cond = conditioning(p, n, residuals, weights, R_lidar_tls, cfg.quality.condition_length_m)
        rmse = float(np.sqrt(np.mean(residuals**2)))
    return Quality(
        fitness=len(near_p) / max(n_source, 1),
        inlier_rmse_m=rmse,
        overlap=overlap(
            source_lidar,
            tree,
            T_tls_lidar,
            t.overlap_voxel_m,
            t.overlap_distance_m,
            t.overlap_angle_deg,
        ),
        conditioning=cond,
        settled_m=settled_m,
        settled_deg=settled_deg,
        n_source=n_source,
        n_target=len(level.target.points),
        residuals_m=residuals,
    )


def _no_conditioning() -> Conditioning:
    return Conditioning(np.zeros(6), 0.0, np.zeros(6), "no correspondences", np.full(3, np.inf),
                        np.full(3, np.inf))  # fmt: skip


def _no_quality(n_source: int) -> Quality:
    return Quality(0.0, float("inf"), 0.0, _no_conditioning(), float("inf"), float("inf"), n_source,
                   0, np.zeros(0))  # fmt: skip


def verdict(quality: Quality, thresholds: QualityThresholds) -> tuple[str, ...]:
    """The reasons to reject (empty: accept)."""
    t, q = thresholds, quality
    if q.fitness == 0.0:
        return (f"no overlap: no MEMS point has a TLS point within {t.fitness_distance_m} m",)
    reasons = []
    if q.fitness < t.min_fitness:
        reasons.append(f"fitness {q.fitness:.3f} < {t.min_fitness}")
    if not q.inlier_rmse_m <= t.max_inlier_rmse_m:
        reasons.append(f"inlier RMSE {q.inlier_rmse_m:.4f} m > {t.max_inlier_rmse_m} m")
    if q.overlap < t.min_overlap:
        reasons.append(f"overlap {q.overlap:.3f} < {t.min_overlap}")
    if q.conditioning.ratio < t.min_condition:
        reasons.append(
            f"degenerate geometry: condition {q.conditioning.ratio:.2e} < {t.min_condition:.0e} "
            f"(weak: {q.conditioning.weak})"
        )
    if q.settled_m > t.settle_m or q.settled_deg > t.settle_deg:
        reasons.append(f"not converged: last stage still moves {q.settled_m * 1000:.2f} mm / "
                       f"{q.settled_deg:.4f} deg")  # fmt: skip
    return tuple(reasons)


# --- cropping -------------------------------------------------------------------------------


def crop_box(
    target: np.ndarray, source_lidar: np.ndarray, T_tls_lidar, margin_m: float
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


# --- global registration --------------------------------------------------------------------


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


def _features(points: np.ndarray, voxel: float, cfg: GlobalConfig):
    import open3d as o3d

    cloud = _cloud(points).voxel_down_sample(voxel)
    cloud.estimate_normals(
        o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.normal_radius_factor * voxel, max_nn=30)
    )
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        cloud,
        o3d.geometry.KDTreeSearchParamHybrid(radius=cfg.fpfh_radius_factor * voxel, max_nn=100),
    )
    return cloud, fpfh


# --- the whole alignment --------------------------------------------------------------------


@dataclass(frozen=True)
class _Attempt:
    T_tls_lidar: np.ndarray
    quality: Quality
    reasons: tuple[str, ...]
    method: str

    def score(self) -> tuple:
        # accepted first, then the most overlap explained, then the smallest residual
        q = self.quality
        return (not self.reasons, round(q.fitness * q.overlap, 3), -q.inlier_rmse_m)


def _attempt(source, source_pts, broad_levels, broad, bound: _Bound, cfg, method: str):
    """One start refined and judged."""
    T, levels = coarse_to_fine(source, broad_levels, broad, bound, cfg)
    quality = evaluate(levels, cfg.stages, T, source_pts, cfg)
    reasons = verdict(quality, cfg.quality)
    if not bound.holds(T):
        reasons += (
            f"left the initial error bound: moved {translation_error_m(T, bound.T0):.2f} m / "
            f"{rotation_angle_deg(T, bound.T0):.1f} deg from its start",
        )
    return _Attempt(T, quality, reasons, method)


def _prepare(source: dict, broad: np.ndarray, cfg: RegistrationConfig) -> dict:
    coarse, _ = _split(cfg)
    return _levels(source, broad, coarse, cfg) if coarse else {}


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


def scene_conditioning(source: dict, cfg: RegistrationConfig) -> Conditioning:
    """Conditioning of the MEMS scene alone, from the MEMS points' own normals (lidar frame):
    which motions the surfaces it sees could constrain at all, before any TLS is involved. A
    flat wall leaves two translations and a rotation free whatever the scan and the pose."""
    voxel = (
        min(v for v in source if v >= cfg.scene_voxel_m)
        if max(source) >= cfg.scene_voxel_m
        else max(source)
    )
    cloud = _source_normals(source[voxel], cfg)
    p, n = np.asarray(cloud.points), np.asarray(cloud.normals)
    return conditioning(
        p, n, np.zeros(len(p)), np.ones(len(p)), np.eye(3), cfg.quality.condition_length_m
    )


def _align(source_lidar, target_tls, T_lidar_tls_init, cfg: RegistrationConfig) -> Alignment:
    start = time.perf_counter()
    source = _valid(source_lidar, "MEMS source", cfg.min_points)
    target = _valid(target_tls, "TLS target", cfg.min_points)
    pyramid = _capped(_voxel_chain(source, [s.voxel_m for s in cfg.stages]), cfg.max_source_points)
    scene = scene_conditioning(pyramid, cfg)
    if scene.ratio < cfg.quality.min_condition:
        # no registration can be trusted on such a scene: say so rather than guess
        return Alignment(
            T_lidar_tls=np.eye(4) if T_lidar_tls_init is None else np.asarray(T_lidar_tls_init),
            quality=replace(_no_quality(len(source)), conditioning=scene),
            accepted=False,
            reasons=(
                f"degenerate geometry: the MEMS scene's condition {scene.ratio:.2e} < "
                f"{cfg.quality.min_condition:.0e} (weak: {scene.weak})",
            ),
            method="none",
            candidates=0,
            seconds=time.perf_counter() - start,
        )
    attempts: list[_Attempt] = []
    if T_lidar_tls_init is not None and cfg.fallback != "always":
        T0 = invert(as_transform(T_lidar_tls_init, "T_lidar_tls_init"))
        margin = crop_margin(
            source, cfg.initial_error_m, cfg.initial_error_deg, cfg.stages[0].max_distance_m
        )
        broad = crop_box(target, source, T0, margin)
        if len(broad) >= cfg.min_points:
            bound = _Bound(
                T0, cfg.initial_error_m, cfg.initial_error_deg, cfg.bound_factor, cfg.rotation_grid
            )
            with contextlib.suppress(AlignmentError):
                levels = _prepare(pyramid, broad, cfg)
                attempts.append(_attempt(pyramid, source, levels, broad, bound, cfg, "initial"))
    if cfg.fallback != "never" and not (attempts and not attempts[0].reasons):
        attempts += _global(pyramid, source, target, T_lidar_tls_init, cfg)
    if not attempts:
        where = "around the initial guess" if T_lidar_tls_init is not None else "anywhere"
        return Alignment(
            T_lidar_tls=np.eye(4) if T_lidar_tls_init is None else np.asarray(T_lidar_tls_init),
            quality=_no_quality(len(source)),
            accepted=False,
            reasons=(f"no overlap: no pose matches the MEMS points to the TLS scan {where}",),
            method="none",
            candidates=0,
            seconds=time.perf_counter() - start,
        )
    best = max(attempts, key=_Attempt.score)
    return Alignment(
        T_lidar_tls=invert(best.T_tls_lidar),
        quality=best.quality,
        accepted=not best.reasons,
        reasons=best.reasons,
        method=best.method,
        candidates=len(attempts),
        seconds=time.perf_counter() - start,
    )


def _global(pyramid, source, target, T_lidar_tls_init, cfg: RegistrationConfig) -> list[_Attempt]:
    """FPFH + RANSAC candidates (and the guess itself, from a wide grid of rotations), each
    refined by the coarse-to-fine ICP. With a (poor) guess, the search is confined to its
    stated error (`GlobalConfig.initial_error_*`): in a street that repeats itself, a far-away
    stretch can fit as well as the right one."""
    g = cfg.global_
    guess = None
    if T_lidar_tls_init is not None:
        T0 = invert(as_transform(T_lidar_tls_init, "T_lidar_tls_init"))
        guess = _Bound(T0, g.initial_error_m, g.initial_error_deg, cfg.bound_factor, 1)
        margin = crop_margin(
            source, g.initial_error_m, g.initial_error_deg, cfg.stages[0].max_distance_m
        )
        target = crop_box(target, source, T0, margin)
        if len(target) < cfg.min_points:
            return []
    levels = _prepare(pyramid, target, cfg)
    starts = []
    if guess is not None:
        grid = g.guess_rotation_grid
        starts.append(replace(guess, grid=grid))
    for T in global_candidates(source, target, g):
        if guess is None or guess.holds(T):
            error_m, error_deg = g.candidate_error_m, g.candidate_error_deg
            starts.append(_Bound(T, error_m, error_deg, cfg.bound_factor, g.rotation_grid))
    attempts = []
    for bound in starts:
        with contextlib.suppress(AlignmentError):
            attempt = _attempt(pyramid, source, levels, target, bound, cfg, "global")
            if guess is not None and not guess.holds(attempt.T_tls_lidar):
                reasons = (*attempt.reasons, "left the initial error bound")
                attempt = replace(attempt, reasons=reasons)
            attempts.append(attempt)
    return _unambiguous(attempts, g)


def _unambiguous(attempts: list[_Attempt], g: GlobalConfig) -> list[_Attempt]:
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
    why = (
        f"ambiguous: accepted global candidates {translation_error_m(a.T_tls_lidar, b.T_tls_lidar):.2f} m / "
        f"{rotation_angle_deg(a.T_tls_lidar, b.T_tls_lidar):.2f} deg apart"
    )
    return [replace(x, reasons=(*x.reasons, why)) for x in attempts]


def _valid(points: np.ndarray, what: str, min_points: int) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise AlignmentError(f"{what}: expected points (N, 3), got shape {points.shape}")
    points = points[np.isfinite(points).all(axis=1)]
    if len(points) < min_points:
        raise AlignmentError(f"{what}: {len(points)} points, at least {min_points} are needed")
    return points
