"""lead-calibrate's configuration: `CalibrateConfig` and its parts, one strict pydantic model
each (unknown keys are errors): how a station's MEMS points are gathered (`AccumulateConfig`),
how they are registered to its scan (`RegistrationConfig`: the ICP stages, the global search,
the quality thresholds), how T_cam_lidar is refined (`RefineConfig`) and the QA pictures
(`QaConfig`). YAML keys are the field names (`registration.global` for `global_`).
"""

from __future__ import annotations

import itertools
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from dataset.errors import CalibrationFileError
from rig.settings import validate

_STRICT = ConfigDict(extra="forbid", frozen=True)

# How a station's MEMS points were gathered, and where its registration started from (the
# guess, the global search, or nowhere: not registered).
AccumulationMethod = Literal["static", "odometry"]
RegistrationMethod = Literal["initial", "global", "none"]


# --- accumulation ---------------------------------------------------------------------------


class AccumulateConfig(BaseModel):
    """How a station's MEMS points are gathered. Lengths in metres, times in nanoseconds."""

    model_config = _STRICT

    sweep_ns: int = Field(default=100_000_000, gt=0)  # one odometry frame
    min_range_m: float = Field(default=3.0, ge=0)  # the Tele-15's blind zone
    max_range_m: float = Field(default=1000.0, gt=0)
    drop_noise_tagged: bool = True  # tag bits flag dust/rain (intensity) and spatial outliers
    # "static": plain accumulation; "odometry": always deskew + KISS-ICP; "auto": odometry
    # only when the IMU or the odometry says the vehicle moved in the window
    motion: Literal["auto", "static", "odometry"] = "auto"
    # "rig": rig.yaml's window; "detect": the still interval (IMU + odometry) that overlaps it
    window: Literal["rig", "detect"] = "rig"
    still_gyro_rad_s: float = Field(default=0.02, gt=0)
    still_acc_spread_g: float = Field(default=0.02, gt=0)  # std of |specific force| in a frame
    # odometry over still_span_ns (KISS-ICP on the narrow cone jitters even at rest)
    still_speed_mps: float = Field(default=0.4, gt=0)
    still_span_ns: int = Field(default=500_000_000, gt=0)
    min_still_ns: int = Field(default=500_000_000, gt=0)
    # KISS-ICP for a narrow 14.5 x 16.2 degree cone: small voxels, a shorter range
    odometry_voxel_m: float = Field(default=0.5, gt=0)
    odometry_max_range_m: float = Field(default=150.0, gt=0)


# --- registration ---------------------------------------------------------------------------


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
    # last: k = 2 x the combined noise (2 cm MEMS, 5 mm TLS): a wider kernel lets mixed edge
    # correspondences bias the result, a narrower one loses rotation precision; a short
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
    # a candidate whose coarse stages end this close to a pose already refined is not refined
    # again: the fine stages would take it to the same pose
    same_basin_m: float = Field(default=0.25, ge=0)
    same_basin_deg: float = Field(default=0.5, ge=0)


class QualityThresholds(BaseModel):
    """What an accepted station must show. Lengths in metres.

    The checks follow what the scan can show (`dataset.calibration.rays`), not fixed fitness
    figures: the MEMS points the scanner's rays pass through or stop at must mostly be where
    the rays stopped, and the residual must be what both sensors' noise makes it."""

    model_config = _STRICT

    # the sensors' range noise (1 sigma; Tele-15 and VZ-2000 datasheets): the residual a
    # correct alignment leaves is their combination, sqrt(mems^2 + tls^2)
    mems_sigma_m: float = Field(default=0.02, gt=0)
    tls_sigma_m: float = Field(default=0.005, gt=0)
    # a point is explained when it lies within this many combined sigmas of where the scan's
    # rays around its direction stopped
    ray_sigmas: float = Field(default=3.0, gt=0)
    # explained / (explained + contradicted) at least this: moving objects, vegetation and
    # thin structures between the scan's rays contradict a correct alignment only here and
    # there; another street or a pose off by a degree is contradicted on a quarter or more
    min_consistency: float = Field(default=0.85, ge=0, le=1)
    # the points judged by the rays (an even subset of the MEMS points), and how many of them
    # must be explained: too few say nothing whatever their fraction
    ray_points: int = Field(default=20_000, ge=100)
    min_explained: int = Field(default=200, ge=1)
    max_rmse_sigmas: float = Field(default=2.5, gt=0)  # inlier RMSE <= this x combined sigma
    # fitness and overlap are reported (not judged): fitness counts last-level MEMS points
    # with a TLS point within fitness_distance_m; overlap the occupied voxels holding a point
    # with a TLS neighbour within overlap_distance_m + range x twice the scan's angular step
    fitness_distance_m: float = Field(default=0.5, gt=0)
    overlap_voxel_m: float = Field(default=1.0, gt=0)
    overlap_distance_m: float = Field(default=0.3, gt=0)
    # smallest / largest eigenvalue of the point-to-plane normal matrix, rotations scaled by
    # condition_length_m: 5 mm per 0.01 degree (the accuracy asked), so that a step of one
    # tolerance costs alike in every direction
    min_condition: float = Field(default=1e-4, gt=0, lt=1)
    condition_length_m: float = Field(default=28.65, gt=0)
    # the last stage, rerun from its own result, must move less than this (converged)
    settle_m: float = Field(default=0.001, gt=0)
    settle_deg: float = Field(default=0.002, gt=0)
    # the 95 % error bound (`quality.error_bound`): a block bootstrap over blocks of this
    # size and this many resamples, with the spread of the last stage rerun on variants of the
    # scan (normals from these neighbour counts, each half of its points; this many
    # iterations from the solution) times bound_spread_factor
    bound_block_m: float = Field(default=4.0, gt=0)
    bound_replicates: int = Field(default=400, ge=20)
    bound_normal_neighbours: tuple[Annotated[int, Field(ge=3)], ...] = Field(
        default=(8, 40), min_length=1
    )
    bound_iterations: int = Field(default=20, ge=1)
    bound_spread_factor: float = Field(default=2.8, gt=0)

    @property
    def sigma_m(self) -> float:
        """The combined range noise of both sensors (1 sigma, metres)."""
        return float((self.mems_sigma_m**2 + self.tls_sigma_m**2) ** 0.5)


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


# --- extrinsic refinement and QA ----------------------------------------------------------


class RefineConfig(BaseModel):
    """How --refine-extrinsic searches. Pixels unless said otherwise."""

    model_config = _STRICT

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
    # relative score gain to apply it (None: the method's own, see `gain_to_apply`). The edge
    # score has a bias of its own, so its smaller gains come from a good extrinsic and are left
    # alone.
    min_gain: float | None = Field(default=None, ge=0)
    max_edge_points: int = Field(default=20_000, ge=100)
    method: Literal["mi", "edges"] = "mi"
    # mutual information: (image blur sigma px, Nelder-Mead's first step deg) per level, coarse
    # to fine; the reflectance and grey-level histogram bins; the scan points scored per frame
    mi_levels: tuple[tuple[float, float], ...] = ((4.0, 1.0), (1.5, 0.3), (0.0, 0.1))
    mi_bins: int = Field(default=32, ge=4, le=256)
    mi_max_range_m: float = Field(default=300.0, gt=0)
    mi_max_points: int = Field(default=200_000, ge=100)
    # an optimum that moves by more than this over bootstrap resamples (one sigma, any axis) is
    # not trusted, whatever its gain
    max_std_deg: float = Field(default=0.3, gt=0)
    seed: int = 0

    @model_validator(mode="after")
    def _levels(self) -> RefineConfig:
        if not self.mi_levels or any(b < 0 or st <= 0 for b, st in self.mi_levels):
            raise ValueError(
                f"mi_levels must be (blur_px >= 0, step_deg > 0) pairs, got {self.mi_levels}"
            )
        return self

    @property
    def gain_to_apply(self) -> float:
        """min_gain, or the method's own. MI: any gain. Its optimum is the estimate; no gain
        threshold tells a good start from a bad one, since even from the true extrinsic the MI
        gains a little (its own bias), and from a small error not much more."""
        if self.min_gain is not None:
            return self.min_gain
        return 0.0 if self.method == "mi" else 0.10


class QaConfig(BaseModel):
    """The QA pictures (`dataset.calibration.qa`)."""

    model_config = _STRICT

    enabled: bool = True
    point_radius_px: int = Field(default=1, ge=0)
    histogram_range_m: float = Field(default=0.15, gt=0)


class CalibrateConfig(BaseModel):
    """lead-calibrate's whole configuration (YAML: the same keys; unknown keys are errors)."""

    model_config = _STRICT

    accumulate: AccumulateConfig = Field(default_factory=AccumulateConfig)
    registration: RegistrationConfig = Field(default_factory=RegistrationConfig)
    qa: QaConfig = Field(default_factory=QaConfig)
    # Refine T_cam_lidar from the accepted stations' frames (`dataset.calibration.extrinsic`;
    # applied only when it raises the score enough). On by default: a factory extrinsic off by
    # a pixel's worth of rotation already biases the ground truth of the far ground, and the
    # stations give what it needs for free.
    refine_extrinsic: bool = True
    refine: RefineConfig = Field(default_factory=RefineConfig)
    refine_frames_per_station: int = Field(default=4, ge=1)


def config_from_dict(data: dict | None, source: str = "config") -> CalibrateConfig:
    """A CalibrateConfig from parsed YAML (None: the defaults); CalibrationFileError naming
    each bad key otherwise."""
    if data is None:
        return CalibrateConfig()
    if not isinstance(data, dict):
        raise CalibrationFileError(f"{source}: expected a mapping, got {type(data).__name__}")
    return validate(CalibrateConfig, data, source, CalibrationFileError)


def config_dict(cfg: CalibrateConfig) -> dict:
    """The resolved config as plain data (YAML keys, e.g. `registration.global`)."""
    return cfg.model_dump(mode="json", by_alias=True)
