"""Everything `lead-build-dataset` can be told: `BuildConfig` (YAML with --config; --dump-config
prints it), one strict pydantic model per part (unknown keys are errors at every level). The
partial depth's and the ground truth's settings belong to the renderer (`dataset.render`)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from dataset import kitti
from dataset.render import GroundTruthConfig, PartialDepthConfig


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SplitConfig(_Strict):
    """How the drive frames split into train and val (station frames are test)."""

    val_fraction: float = Field(default=0.0, ge=0, le=1)
    val_block_frames: int = Field(default=50, ge=1)  # consecutive frames go to the same split
    seed: int = 0
    station_frames_in_train: bool = False  # keep test frames out of training by default


class KittiConfig(_Strict):
    """`--kitti ROOT`: resampling of the ground truth into a MEMS-like partial depth."""

    modes: tuple[Literal["center", "sparse", "random", "bottom"], ...] = ("center",)
    crop_fov_deg: tuple[float, float] = kitti.TELE15_FOV_DEG
    crop_size_px: tuple[int, int] | None = None  # (width, height); None: from crop_fov_deg
    sparse_stride: int = Field(default=4, ge=1)
    random_shift: float = Field(default=0.5, ge=0, le=1)
    seed: int = 0
    split_files: dict[Literal["train", "val", "test"], str] = Field(default_factory=dict)


class CardConfig(_Strict):
    """The dataset card (`dataset.card`)."""

    pictures: int = Field(default=4, ge=0)  # samples shown (image / partial / ground truth)
    histogram_samples: int = Field(default=200, ge=1)  # depth maps read per split for histograms


class BuildConfig(_Strict):
    """Everything `lead-build-dataset` can be told (YAML with --config; --dump-config prints it)."""

    workers: int = Field(default=1, ge=1)
    undistort: bool = True  # store pinhole images (what model/ warps) and render depth for them
    executor: Literal["local", "ray"] = "local"
    ray_address: str | None = None  # None: a local Ray instance with `workers` CPUs
    in_flight_per_worker: int = Field(default=4, ge=1)
    fsync: bool = True
    partial: PartialDepthConfig = PartialDepthConfig()
    ground_truth: GroundTruthConfig = GroundTruthConfig()
    splits: SplitConfig = SplitConfig()
    kitti: KittiConfig = KittiConfig()
    card: CardConfig = CardConfig()
