"""The task of one sample, run by any executor (`run_task`): the sample's images stored as PNG
(undistorted to pinhole when the build says so), its partial depth and ground truth rendered,
and its manifest record returned. A task writes its files under temporary names and renames
them; any failure becomes the result's error, never an exception, so the build goes on.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dataset import kitti, store
from dataset.build.config import BuildConfig
from dataset.build.plan import FrameRef, KittiTask, LeadTask, Travel
from dataset.build.station_view import STATION_CACHE, station_ground_truth
from dataset.card import DepthStats
from dataset.errors import BuildError
from dataset.render import render_partial_depth
from rig.camera import Intrinsics, undistort_image
from rig.errors import LeadError
from rig.files import OutputError, atomic_write

Stats = dict[str, DepthStats]  # depth map path relative to DS -> its figures for the card


@dataclass(frozen=True)
class TaskResult:
    """stats: {depth map path relative to DS: `dataset.card.DepthStats`} of the maps written,
    for the dataset card (which need not read them back)."""

    sample_id: str
    record: store.SampleRecord | None
    error: str | None
    seconds: float
    stats: Stats = field(default_factory=dict)


def run_task(task: LeadTask | KittiTask, ds: str, cfg: BuildConfig) -> TaskResult:
    """Build one sample (any executor calls this). Any failure of the sample (bad input, a
    decoder's error, a full disk) becomes `error`, never a raise: the build lists it, and a
    rerun tries the sample again."""
    t0 = time.perf_counter()
    stats: Stats = {}
    try:
        record = _BUILDERS[type(task)](task, Path(ds), cfg, stats)
        return TaskResult(task.sample_id, record, None, time.perf_counter() - t0, stats)
    except Exception as err:
        msg = " ".join(f"{type(err).__name__}: {err}".split())
        return TaskResult(task.sample_id, None, msg, time.perf_counter() - t0)


def run_batch(tasks: Sequence[LeadTask | KittiTask], ds: str, cfg: BuildConfig) -> list[TaskResult]:
    """`run_task` over tasks in a row, in one worker: consecutive frames share their
    neighbours' images, which the first of them stores (two workers would both encode them)."""
    return [run_task(t, ds, cfg) for t in tasks]


def _write_depth(ds: Path, rel: str, depth: np.ndarray, fsync: bool, stats: Stats) -> None:
    store.write_depth(ds / rel, depth, fsync=fsync)
    stats[rel] = DepthStats.of(depth)


@dataclass(frozen=True)
class _Neighbours:
    """The stored frames t-1 and t+1 (relative to DS; None: there is none or it cannot be
    read), and how many of those the sample has were dropped as unreadable."""

    prev: str | None
    next: str | None
    dropped: int


def _neighbours(
    store_prev: Callable[[], str | None] | None, store_next: Callable[[], str | None] | None
) -> _Neighbours:
    """Store the neighbours (None: the sample has none on that side). A neighbouring frame
    that cannot be read is left out: the sample keeps its own frame. One that cannot be
    written (a full disk) fails the sample, so that a rerun stores it."""

    def kept(store_it: Callable[[], str | None] | None) -> str | None:
        try:
            return None if store_it is None else store_it()
        except OutputError:
            raise
        except (LeadError, OSError):
            return None

    prev, nxt = kept(store_prev), kept(store_next)
    dropped = (store_prev is not None and prev is None) + (store_next is not None and nxt is None)
    return _Neighbours(prev, nxt, dropped)


def _record(
    task: LeadTask | KittiTask,
    ds: Path,
    cfg: BuildConfig,
    stats: Stats,
    *,
    image: str,
    neighbours: _Neighbours,
    partial: np.ndarray,
    gt: np.ndarray | None,
    intrinsics: Intrinsics,
    source: store.SourceRecord,
    quality: store.QualityFlags,
    resampling: str | None = None,
) -> store.SampleRecord:
    """Write a sample's depth maps (the ground truth first) and return its manifest record."""
    partial_rel = f"partial/{task.sample_id}.tif"
    gt_rel = None if gt is None else f"gt/{task.sample_id}.tif"
    if gt is not None and gt_rel is not None:
        _write_depth(ds, gt_rel, gt, cfg.fsync, stats)
    _write_depth(ds, partial_rel, partial, cfg.fsync, stats)
    return store.SampleRecord(
        id=task.sample_id,
        split=task.split,
        image=image,
        partial_depth=partial_rel,
        gt=gt_rel,
        prev_image=neighbours.prev,
        next_image=neighbours.next,
        intrinsics=store.IntrinsicsRecord.of(intrinsics),
        source=source,
        resampling=resampling,
        travel_m=_neighbour_travel(task.travel_m, neighbours.prev, neighbours.next),
        quality=quality,
    )


def _neighbour_travel(travel_m: Travel, prev: str | None, nxt: str | None) -> Travel | None:
    """A sample's `SampleRecord.travel_m`: a distance only towards a neighbour the sample kept
    (its image was copied), and None when neither is known."""
    pair = (travel_m[0] if prev else None, travel_m[1] if nxt else None)
    return None if pair == (None, None) else pair


# --- rig captures ---------------------------------------------------------------------------


def _store_frame(ref: FrameRef, ds: Path, task: LeadTask, fsync: bool) -> str:
    """Store a camera frame as 8-bit RGB PNG, undistorted into `task.intrinsics` when those
    differ from the camera's (once: an existing file is complete)."""
    dest = ds / ref.stored
    if not dest.is_file():
        img = ref.frame.image()
        if task.raw_intrinsics != task.intrinsics:
            img = undistort_image(img, task.raw_intrinsics, task.intrinsics)
        atomic_write(dest, store.encode_png(img), fsync=fsync)
    return ref.stored


def _build_lead(task: LeadTask, ds: Path, cfg: BuildConfig, stats: Stats) -> store.SampleRecord:
    p = cfg.partial
    if len(task.points_lidar) == 0:
        raise BuildError(
            f"{task.capture} {task.frame_name}: no LiDAR point in the {p.window_ms:g} ms window "
            "around the frame (recording gap, or the frame lies outside the recording)"
        )

    def stored(ref: FrameRef | None) -> Callable[[], str] | None:
        return None if ref is None else lambda: _store_frame(ref, ds, task, cfg.fsync)

    image = _store_frame(task.frame, ds, task, cfg.fsync)
    neighbours = _neighbours(stored(task.prev), stored(task.next))
    partial = render_partial_depth(task.intrinsics, task.points_lidar, task.T_cam_lidar, p)
    quality: store.QualityFlags = {
        "neighbours_dropped": neighbours.dropped,
        "lidar_points": len(task.points_lidar),
        "lidar_ok": bool(task.lidar_ok),
        "lidar_covered": bool(task.lidar_covered),
        "partial_pixels": int((partial > 0).sum()),
    }
    gt = None
    if task.station is not None:
        gt, flags = station_ground_truth(task, partial, cfg.ground_truth, cache=ds / STATION_CACHE)
        quality.update(flags)
    source = store.SourceRecord(
        kind="lead",
        capture=task.capture,
        frame=task.frame_name,
        station=None if task.station is None else task.station.name,
        timestamp_ns=int(task.timestamp_ns),
    )
    return _record(task, ds, cfg, stats, image=image, neighbours=neighbours, partial=partial,
                   gt=gt, intrinsics=task.intrinsics, source=source, quality=quality)  # fmt: skip


# --- KITTI ----------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _kitti_calibration(date_dir: str) -> kitti.KittiCalibration:
    return kitti.KittiCalibration.from_folder(date_dir)


def _copy_image(src: Path, ds: Path, rel: str, fsync: bool) -> str:
    """Copy an image file as is, once it decodes (an existing copy is complete)."""
    if not (ds / rel).is_file():
        store.read_image(src)
        atomic_write(ds / rel, Path(src).read_bytes(), fsync=fsync)
    return rel


def _build_kitti(task: KittiTask, ds: Path, cfg: BuildConfig, stats: Stats) -> store.SampleRecord:
    k = cfg.kitti
    f = task.frame
    calib = _kitti_calibration(str(f.date_dir))
    img = store.read_image(f.image)  # also checks that the image is readable
    height, width = img.shape[:2]
    if f.groundtruth is not None:
        gt, gt_kind = store.read_kitti_png(f.groundtruth), "improved"
        if gt.shape != (height, width):
            raise kitti.KittiError(
                f"{f.groundtruth}: {gt.shape[::-1]} pixels, the image {width}x{height}"
            )
    elif f.velodyne is not None:
        velo = kitti.read_velodyne(f.velodyne)
        gt, gt_kind = (
            kitti.project_velodyne(velo, calib.projection(f.cam), width, height),
            "velodyne",
        )
    else:
        raise kitti.KittiError(
            f"{f.drive} {f.frame}: neither improved ground truth nor a Velodyne scan"
        )
    K = calib.K(f.cam)
    crop = k.crop_size_px or kitti.crop_size(K, width, height, k.crop_fov_deg)
    size = (min(crop[0], width), min(crop[1], height))
    window = kitti.crop_window(
        task.mode, width, height, size, rng=kitti.sample_rng(k.seed, task.sample_id),
        random_shift=k.random_shift,
    )  # fmt: skip
    partial = kitti.resample(gt, task.mode, window, stride=k.sparse_stride)

    def copied(src: Path | None, rel: str | None) -> Callable[[], str] | None:
        if src is None or rel is None:
            return None
        return lambda: _copy_image(src, ds, rel, cfg.fsync)

    image = _copy_image(f.image, ds, task.image, cfg.fsync)
    neighbours = _neighbours(copied(f.prev_image, task.prev), copied(f.next_image, task.next))
    quality: store.QualityFlags = {
        "neighbours_dropped": neighbours.dropped,
        "gt_kind": gt_kind,
        "window": ",".join(str(v) for v in window),
        "gt_pixels": int((gt > 0).sum()),
        "partial_pixels": int((partial > 0).sum()),
    }
    intr = Intrinsics(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    source = store.SourceRecord(kind="kitti", capture=f.drive, frame=f.frame)
    return _record(task, ds, cfg, stats, image=image, neighbours=neighbours, partial=partial,
                   gt=gt, intrinsics=intr, source=source, quality=quality,
                   resampling=task.mode)  # fmt: skip


_BUILDERS: dict[type, Callable[[Any, Path, BuildConfig, Stats], store.SampleRecord]] = {
    LeadTask: _build_lead,
    KittiTask: _build_kitti,
}
