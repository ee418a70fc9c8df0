"""Whether to trust a registration: what the scan's rays say about the aligned MEMS points
(`dataset.calibration.rays`: explained, contradicted, hidden), the point-to-plane inlier RMSE
against both sensors' noise, the conditioning of the point-to-plane system at the solution (a
flat wall leaves directions unconstrained), whether the last ICP stage has settled, and the
verdict on them. Fitness and overlap are reported beside them.

`attempt` refines one start (`dataset.calibration.icp.coarse_to_fine`) and judges it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from dataset.calibration.config import (
    IcpStage,
    QualityThresholds,
    RegistrationConfig,
    RegistrationMethod,
)
from dataset.calibration.icp import (
    Bound,
    Level,
    Pyramid,
    coarse_to_fine,
    icp_stage,
    point_cloud,
    with_normals,
)
from dataset.calibration.rays import RayCheck, ScanRays, angular_cells, ray_check
from rig.geometry import invert, rotation_angle_deg, transform_points, translation_error_m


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
    inlier_rmse_m: RMS point-to-plane residual of the last stage's correspondences. overlap:
    fraction of the MEMS cloud's occupied voxels holding a point with a TLS neighbour within the
    overlap distance. rays: what the scan's rays say about (an even subset of) the MEMS
    points. scan_step_deg: the scan's angular step, measured from it.
    residuals_m: (K,) signed point-to-plane residuals of the last-stage inliers.
    bound95_rotation_deg / bound95_translation_m: the 95 % bound on the whole rotation error and
    on the norm of the translation error of `T_lidar_tls` (`error_bound`)."""

    fitness: float
    rays: RayCheck
    scan_step_deg: float
    inlier_rmse_m: float
    overlap: float
    conditioning: Conditioning
    settled_m: float
    settled_deg: float
    n_source: int
    n_target: int
    residuals_m: np.ndarray = field(repr=False)
    bound95_rotation_deg: float = float("inf")
    bound95_translation_m: float = float("inf")


# --- the figures ----------------------------------------------------------------------------


def _correspondences(
    tree: cKDTree, level: Level, T_tls_lidar: np.ndarray, max_distance: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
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


def conditioning(
    p_tls: np.ndarray,
    normals: np.ndarray,
    residuals: np.ndarray,
    weights: np.ndarray,
    R_lidar_tls: np.ndarray,
    length_m: float,
) -> Conditioning:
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


def _pose_change(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """How far apart two `T_tls_lidar` put the station: rotation (deg), and the distance
    between the translations of their `T_lidar_tls` (m)."""
    return (
        float(rotation_angle_deg(T_a, T_b)),
        float(translation_error_m(invert(T_a), invert(T_b))),
    )


def variant_spread(
    level: Level,
    stage: IcpStage,
    T_tls_lidar: np.ndarray,
    neighbours: int,
    step_rad: float,
    cfg: QualityThresholds,
) -> tuple[float, float]:
    """RMS change of the solution (rotation deg, translation m) when the last stage is rerun
    from it on other, equally valid views of the same scan: its normals from fewer and from
    more neighbours (`cfg.bound_normal_neighbours`), and each half of its points alone, as a
    checkerboard of the scanner's angular grid (`step_rad`): a scan with half the rays, whose
    normals come from `neighbours`. What the sampling and the normals do to the pose shows in
    how far it moves."""
    target = level.target
    variants = [with_normals(target, k) for k in cfg.bound_normal_neighbours]
    if step_rad > 0:
        u = np.asarray(target.points)
        cells = angular_cells(u / np.linalg.norm(u, axis=1, keepdims=True), step_rad)
        black = (cells.sum(axis=1) % 2) == 0
        for half in (np.flatnonzero(black), np.flatnonzero(~black)):
            variants.append(with_normals(target.select_by_index(half.tolist()), neighbours))

    moves = []
    for tgt in variants:
        if len(tgt.points) < 10:
            continue
        T = icp_stage(Level(level.voxel_m, level.source, tgt), stage, T_tls_lidar,
                      iterations=cfg.bound_iterations)  # fmt: skip
        moves.append(_pose_change(T, T_tls_lidar))
    if not moves:
        return float("inf"), float("inf")
    rms = np.sqrt(np.mean(np.square(moves), axis=0))
    return float(rms[0]), float(rms[1])


def block_bootstrap(
    p_tls: np.ndarray,
    normals: np.ndarray,
    residuals: np.ndarray,
    weights: np.ndarray,
    cfg: QualityThresholds,
) -> tuple[float, float]:
    """The 95th percentiles of the pose change (rotation deg, translation of `T_lidar_tls` m)
    over a block bootstrap of the point-to-plane system at the solution.

    The residuals of real scans are not independent: a patch of the scan sampled coarsely, its
    normals leaning, a few mixed pixels, all alike over metres. So the correspondences are
    grouped into blocks of `cfg.bound_block_m` (tls frame), the blocks resampled (each drawn a
    Poisson(1) number of times, `cfg.bound_replicates` times), and for each resample the
    Gauss-Newton step from the solution solved: how far the pose would move had the station
    seen another draw of such patches.

    p_tls: (K, 3) source points at the solution (tls frame); normals: (K, 3) their target
    normals; residuals, weights: (K,) the signed residuals and their kernel weights.
    """
    w = np.asarray(weights, np.float64)
    if len(p_tls) < 6 or w.sum() < 6:
        return float("inf"), float("inf")
    c = np.average(p_tls, axis=0, weights=w)
    J = np.hstack([normals, np.cross(p_tls - c, normals)])  # d r / d (translation, rotation)
    keys = np.floor(p_tls / cfg.bound_block_m).astype(np.int64)
    _, block = np.unique(keys, axis=0, return_inverse=True)
    block = block.ravel()
    n_blocks = int(block.max()) + 1
    Hk = np.zeros((n_blocks, 36))
    np.add.at(Hk, block, (w[:, None, None] * J[:, :, None] * J[:, None, :]).reshape(-1, 36))
    gk = np.zeros((n_blocks, 6))
    np.add.at(gk, block, (w * residuals)[:, None] * J)
    rng = np.random.default_rng(0)
    counts = rng.poisson(1.0, (cfg.bound_replicates, n_blocks)).astype(np.float64)
    ridge = 1e-9 * np.trace(Hk.sum(0).reshape(6, 6)) * np.eye(6)
    H = (counts @ Hk).reshape(-1, 6, 6) + ridge
    step0 = -np.linalg.solve(Hk.sum(0).reshape(6, 6) + ridge, gk.sum(0))
    steps = -np.linalg.solve(H, (counts @ gk)[:, :, None])[:, :, 0] - step0
    tau, omega = steps[:, :3], steps[:, 3:]
    # a motion (tau, omega) about c moves the scanner's origin (the translation of
    # T_lidar_tls, up to a rotation) by tau + omega x (0 - c)
    rotation = np.degrees(np.linalg.norm(omega, axis=1))
    translation = np.linalg.norm(tau - np.cross(omega, c), axis=1)
    return float(np.percentile(rotation, 95)), float(np.percentile(translation, 95))


def error_bound(
    bootstrap: tuple[float, float], spread: tuple[float, float], cfg: QualityThresholds
) -> tuple[float, float]:
    """The 95 % bound (rotation deg, translation m): the block bootstrap's 95th percentile
    (the errors that differ from patch to patch) combined in quadrature with
    `cfg.bound_spread_factor` x the variants' RMS change (what every patch shares: sampling
    and normals). The factor: the 95 % point of the norm of a 3-D normal error is 2.8 sigma;
    a variant's change is the difference of two solutions, sqrt(2) sigma; four variants
    estimate that sigma loosely (Student's t with 4 degrees of freedom, 2.78 against 1.96 at
    95 %): 2.8 / sqrt(2) x 2.78 / 1.96 = 2.8."""
    k = cfg.bound_spread_factor
    return (
        float(np.hypot(bootstrap[0], k * spread[0])),
        float(np.hypot(bootstrap[1], k * spread[1])),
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
    source_lidar: np.ndarray,
    tree: cKDTree,
    T_tls_lidar: np.ndarray,
    voxel_m: float,
    distance_m: float,
    step_rad: float,
) -> float:
    """Fraction of the source's occupied `voxel_m` voxels holding a point with a TLS neighbour
    within `distance_m + range * tan(2 step_rad)` (a scanner samples by angle: far surfaces
    are sparser); independent of how densely the MEMS sampled each region.

    tree: a scipy cKDTree over the TLS points (tls frame).
    """
    src = np.asarray(point_cloud(source_lidar).voxel_down_sample(distance_m / 2).points)
    if len(src) == 0:
        return 0.0
    reach = distance_m + np.linalg.norm(src, axis=1) * math.tan(2 * step_rad)
    pts = transform_points(T_tls_lidar, src)
    d, _ = tree.query(pts, k=1, distance_upper_bound=float(reach.max()), workers=-1)
    keys = np.floor(pts / voxel_m).astype(np.int64)
    _, inverse = np.unique(keys, axis=0, return_inverse=True)
    covered = np.zeros(int(inverse.max()) + 1, dtype=bool)
    np.logical_or.at(covered, inverse.ravel(), d <= reach)
    return float(covered.mean())


def _settle(level: Level, stage: IcpStage, T_tls_lidar: np.ndarray) -> tuple[float, float]:
    """How far (m, deg) five more iterations of the last stage move the solution."""
    T2 = icp_stage(level, stage, T_tls_lidar, iterations=5)
    delta = invert(T_tls_lidar) @ T2
    cos = np.clip((np.trace(delta[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(delta[:3, 3])), float(np.degrees(np.arccos(cos)))


def evaluate(
    levels: dict[float, Level],
    stages: Sequence[IcpStage],
    T_tls_lidar: np.ndarray,
    source_lidar: np.ndarray,
    scan: ScanRays,
    cfg: RegistrationConfig,
) -> Quality:
    """Quality figures at a solution (see `Quality`), including the settle check; the error
    bound is left infinite (`bounded` adds it to the attempt that is chosen)."""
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
        cond, rmse = no_conditioning(), float("inf")
    else:
        R_lidar_tls = invert(T_tls_lidar)[:3, :3]
        cond = conditioning(p, n, residuals, weights, R_lidar_tls, cfg.quality.condition_length_m)
        rmse = float(np.sqrt(np.mean(residuals**2)))
    # the raw MEMS points, not the voxel-averaged ones: an average across a depth edge hangs
    # in the air between its surfaces, where the scanner saw through
    src = np.asarray(source_lidar)
    if len(src) > t.ray_points:
        src = src[np.linspace(0, len(src) - 1, t.ray_points).astype(np.int64)]
    rays = ray_check(transform_points(T_tls_lidar, src), scan, t.ray_sigmas * t.sigma_m)
    return Quality(
        fitness=len(near_p) / max(n_source, 1),
        rays=rays,
        scan_step_deg=math.degrees(scan.step_rad),
        inlier_rmse_m=rmse,
        overlap=overlap(
            source_lidar,
            tree,
            T_tls_lidar,
            t.overlap_voxel_m,
            t.overlap_distance_m,
            scan.step_rad,
        ),
        conditioning=cond,
        settled_m=settled_m,
        settled_deg=settled_deg,
        n_source=n_source,
        n_target=len(level.target.points),
        residuals_m=residuals,
    )


def no_conditioning() -> Conditioning:
    """The conditioning of a system without correspondences: nothing constrained."""
    return Conditioning(np.zeros(6), 0.0, np.zeros(6), "no correspondences", np.full(3, np.inf),
                        np.full(3, np.inf))  # fmt: skip


def no_quality(n_source: int) -> Quality:
    """The figures of no registration at all (of `n_source` MEMS points)."""
    return Quality(0.0, RayCheck(0, 0, 0, 0), 0.0, float("inf"), 0.0, no_conditioning(),
                   float("inf"), float("inf"), n_source, 0, np.zeros(0))  # fmt: skip


def verdict(quality: Quality, thresholds: QualityThresholds) -> tuple[str, ...]:
    """The reasons to reject (empty: accept)."""
    t, q = thresholds, quality
    r = q.rays
    if q.fitness == 0.0 or r.explained == 0:
        return (
            "no overlap: no MEMS point lies where the scan's rays stopped "
            f"(within {t.ray_sigmas * t.sigma_m * 1000:.0f} mm)",
        )
    reasons: list[str] = []
    if r.consistency < t.min_consistency:
        reasons.append(
            f"contradicted by the scan: it saw through {1 - r.consistency:.0%} of the MEMS points "
            f"its rays reach (consistency {r.consistency:.3f} < {t.min_consistency})"
        )
    if r.explained < t.min_explained:
        reasons.append(
            f"too little overlap: {r.explained} MEMS points explained by the scan's rays "
            f"< {t.min_explained}"
        )
    rmse_limit = t.max_rmse_sigmas * t.sigma_m
    if not q.inlier_rmse_m <= rmse_limit:
        reasons.append(
            f"inlier RMSE {q.inlier_rmse_m * 1000:.1f} mm > {rmse_limit * 1000:.1f} mm "
            f"({t.max_rmse_sigmas} x both sensors' noise)"
        )
    if q.conditioning.ratio < t.min_condition:
        reasons.append(
            f"degenerate geometry: condition {q.conditioning.ratio:.2e} < {t.min_condition:.0e} "
            f"(weak: {q.conditioning.weak})"
        )
    if q.settled_m > t.settle_m or q.settled_deg > t.settle_deg:
        reasons.append(f"not converged: last stage still moves {q.settled_m * 1000:.2f} mm / "
                       f"{q.settled_deg:.4f} deg")  # fmt: skip
    return tuple(reasons)


def scene_conditioning(source: Pyramid, cfg: RegistrationConfig) -> Conditioning:
    """Conditioning of the MEMS scene alone, from the MEMS points' own normals (lidar frame):
    which motions the surfaces it sees could constrain at all, before any TLS is involved. A
    flat wall leaves two translations and a rotation free whatever the scan and the pose."""
    voxel = (
        min(v for v in source if v >= cfg.scene_voxel_m)
        if max(source) >= cfg.scene_voxel_m
        else max(source)
    )
    cloud = with_normals(source[voxel], cfg.normal_neighbours)
    p, n = np.asarray(cloud.points), np.asarray(cloud.normals)
    return conditioning(
        p, n, np.zeros(len(p)), np.ones(len(p)), np.eye(3), cfg.quality.condition_length_m
    )


# --- one start, refined and judged ------------------------------------------------------------


@dataclass(frozen=True)
class Attempt:
    """A start refined and judged: where it ended (`T_tls_lidar`), its figures, the reasons to
    reject it (empty: accepted) and the method that proposed the start."""

    T_tls_lidar: np.ndarray
    quality: Quality
    reasons: tuple[str, ...]
    method: RegistrationMethod
    levels: dict[float, Level] = field(default_factory=dict, repr=False)  # the fine levels

    def score(self) -> tuple[bool, float, float]:
        # accepted first, then the most of the MEMS points explained and the fewest
        # contradicted, then the smallest residual
        r = self.quality.rays
        return (
            not self.reasons,
            round(r.explained_fraction * r.consistency, 3),
            -self.quality.inlier_rmse_m,
        )


def attempt(
    source: Pyramid,
    source_pts: np.ndarray,
    broad_levels: dict[float, Level],
    broad: np.ndarray,
    bound: Bound,
    scan: ScanRays,
    cfg: RegistrationConfig,
    method: RegistrationMethod,
    T_coarse: np.ndarray | None = None,
) -> Attempt:
    """One start (`bound.T0`) refined by the coarse-to-fine ICP (from `T_coarse` when its
    coarse stages have run already) and judged against the whole `scan` (its rays reach
    beyond any crop)."""
    T, levels = coarse_to_fine(source, broad_levels, broad, bound, cfg, T_coarse)
    quality = evaluate(levels, cfg.stages, T, source_pts, scan, cfg)
    reasons = verdict(quality, cfg.quality)
    if not bound.holds(T):
        reasons += (
            f"left the initial error bound: moved {translation_error_m(T, bound.T0):.2f} m / "
            f"{rotation_angle_deg(T, bound.T0):.1f} deg from its start",
        )
    return Attempt(T, quality, reasons, method, levels)


def bounded(a: Attempt, scan: ScanRays, cfg: RegistrationConfig) -> Attempt:
    """`a` with the 95 % error bound in its quality (`error_bound`): computed for the chosen
    attempt only, as its variant reruns cost a few ICP runs."""
    last = cfg.stages[-1]
    level = a.levels.get(last.voxel_m)
    if level is None:
        return a
    tree = cKDTree(np.asarray(level.target.points))
    p, q, n, _ = _correspondences(tree, level, a.T_tls_lidar, last.max_distance_m)
    residuals = np.sum((p - q) * n, axis=1)
    weights = _tukey_weights(residuals, last.kernel_k_m)
    if weights.sum() < 6:
        return a
    t = cfg.quality
    rot, trans = error_bound(
        block_bootstrap(p, n, residuals, weights, t),
        variant_spread(level, last, a.T_tls_lidar, cfg.normal_neighbours, scan.step_rad, t),
        t,
    )
    quality = replace(a.quality, bound95_rotation_deg=rot, bound95_translation_m=trans)
    return replace(a, quality=quality)
