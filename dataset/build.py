"""Build a dataset (docs/dataset-format.md) from rig captures or from KITTI raw data.

    build_dataset(out, captures=[...] | kitti=ROOT, config) -> BuildSummary

Steps: plan the samples (every camera frame of a drive is a train sample, with its neighbours
t-1 and t+1; the frames of an accepted TLS station are test samples with ground truth) -> skip
those already in the manifest with all their files -> run one task per sample on an executor
(a process pool, or Ray) -> append each finished sample's manifest line -> sort the manifest,
write the split files and the dataset card.

A station's frames share its costly part (`StationView`: the TLS render, the scanner-shadow
check, the motion masks of its frames): the first frame of a station runs alone and leaves the
view in DS/.cache, the station's other frames wait for it (`StationGate`) and read it, and the
drive frames flow past them meanwhile. The cache is cleared when a build starts and ends.

Safety and resumability: a task writes its files under temporary names and renames them; only
the parent process appends manifest lines, after the task returned with every file in place.
A build killed at any point (Ctrl-C, SIGKILL) leaves no line for a partial sample, and a rerun
redoes exactly the samples without a line. A task that fails on bad input reports its error,
is counted, and the build goes on.

The task functions (`run_task`) are module-level and take plain picklable records, so the same
function runs in-process, in a spawned process pool, or on a Ray cluster.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import functools
import hashlib
import io
import math
import multiprocessing
import os
import shutil
import sys
import time
import zipfile
import zlib
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from dataset import kitti as kt
from dataset import render as rd
from dataset import store
from dataset.calibration import calibration_file
from dataset.calibration.calibration_file import CALIBRATION_FILE, CalibrationFile
from dataset.errors import BuildError
from dataset.render import GroundTruthConfig, PartialDepthConfig
from rig.camera import Intrinsics
from rig.errors import LeadError
from rig.files import atomic_write, remove_stale_temporaries
from rig.geometry import invert, transform_points
from rig.timebase import adjusted_gps_to_unix_ns

# --- configuration -----------------------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SplitConfig(_Strict):
    """How the drive frames split into train and val (station frames are test)."""

    val_fraction: float = Field(0.0, ge=0, le=1)
    val_block_frames: int = Field(50, ge=1)  # consecutive frames go to the same split
    seed: int = 0
    station_frames_in_train: bool = False  # keep test frames out of training by default


class KittiConfig(_Strict):
    """`--kitti ROOT`: resampling of the ground truth into a MEMS-like partial depth."""

    modes: tuple[Literal["center", "sparse", "random", "bottom"], ...] = ("center",)
    crop_fov_deg: tuple[float, float] = kt.TELE15_FOV_DEG
    crop_size_px: tuple[int, int] | None = None  # (width, height); None: from crop_fov_deg
    sparse_stride: int = Field(4, ge=1)
    random_shift: float = Field(0.5, ge=0, le=1)
    seed: int = 0
    split_files: dict[Literal["train", "val", "test"], str] = Field(default_factory=dict)


class CardConfig(_Strict):
    pictures: int = Field(4, ge=0)  # samples shown (image / partial / ground truth)
    histogram_samples: int = Field(200, ge=1)  # depth maps read per split for the histograms


class BuildConfig(_Strict):
    """Everything `lead-build-dataset` can be told (YAML with --config; --dump-config prints it)."""

    workers: int = Field(1, ge=1)
    undistort: bool = True  # store pinhole images (what model/ warps) and render depth for them
    executor: Literal["local", "ray"] = "local"
    ray_address: str | None = None  # None: a local Ray instance with `workers` CPUs
    in_flight_per_worker: int = Field(4, ge=1)
    fsync: bool = True
    partial: PartialDepthConfig = PartialDepthConfig()
    ground_truth: GroundTruthConfig = GroundTruthConfig()
    splits: SplitConfig = SplitConfig()
    kitti: KittiConfig = KittiConfig()
    card: CardConfig = CardConfig()


# --- calibration of a capture ------------------------------------------------------------------


def load_calibration(capture_root: Path) -> CalibrationFile | None:
    """CAPTURE/calibration.yaml (lead-calibrate's output), or None when the capture has none."""
    path = Path(capture_root) / CALIBRATION_FILE
    return calibration_file.load(path) if path.is_file() else None


# --- tasks -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameRef:
    """A camera frame to store: its source file (and Bayer pattern), and where it goes in DS."""

    path: str
    stored: str  # relative to DS
    bayer: str | None = None


@dataclass(frozen=True)
class StationRef:
    """An accepted station: its scan, `T_lidar_tls` (4, 4), and the camera frames of its
    window (source paths, Bayer pattern), which show what moved during the scan."""

    name: str
    scan: str
    T_lidar_tls: np.ndarray
    verdict: str = ""
    frames: tuple[str, ...] = ()
    frame_times_ns: tuple[int, ...] = ()  # of `frames`, LiDAR clock
    bayer: str | None = None


@dataclass(frozen=True)
class LeadTask:
    """One sample of a rig capture. points_lidar: (N, 3) float32 metres, LiDAR frame (the MEMS
    window of the frame)."""

    sample_id: str
    split: str
    capture: str
    frame: FrameRef
    prev: FrameRef | None
    next: FrameRef | None
    frame_name: str
    timestamp_ns: int
    intrinsics: Intrinsics  # of the stored images and depth maps
    raw_intrinsics: Intrinsics  # of the camera's frames (equal unless they are undistorted)
    T_cam_lidar: np.ndarray
    points_lidar: np.ndarray
    lidar_ok: bool
    lidar_covered: bool
    station: StationRef | None = None
    # metres driven t-1 -> t and t -> t+1 (GNSS speed over ground), None where unknown
    travel_m: tuple[float | None, float | None] = (None, None)


@dataclass(frozen=True)
class KittiTask:
    """One KITTI sample: a frame and a resampling mode."""

    sample_id: str
    split: str
    mode: str
    frame: kt.KittiFrame
    image: str  # stored paths, relative to DS
    prev: str | None
    next: str | None
    # metres driven t-1 -> t and t -> t+1 (OXTS speed), None where unknown
    travel_m: tuple[float | None, float | None] = (None, None)


@dataclass(frozen=True)
class TaskResult:
    """stats: {depth map path relative to DS: `dataset.card.DepthStats`} of the maps written,
    for the dataset card (which need not read them back)."""

    sample_id: str
    record: store.SampleRecord | None
    error: str | None
    seconds: float
    stats: dict = field(default_factory=dict)


def run_task(task: LeadTask | KittiTask, ds: str, cfg: BuildConfig) -> TaskResult:
    """Build one sample (any executor calls this). Bad input becomes `error`, never a raise."""
    t0 = time.perf_counter()
    stats: dict = {}
    try:
        record = _BUILDERS[type(task)](task, Path(ds), cfg, stats)
        return TaskResult(task.sample_id, record, None, time.perf_counter() - t0, stats)
    except (LeadError, OSError, ValueError) as err:
        msg = f"{type(err).__name__}: {err}"
        return TaskResult(task.sample_id, None, msg, time.perf_counter() - t0)


def run_batch(tasks: Sequence[LeadTask | KittiTask], ds: str, cfg: BuildConfig) -> list[TaskResult]:
    """`run_task` over tasks in a row, in one worker: consecutive frames share their
    neighbours' images, which the first of them stores (two workers would both encode them)."""
    return [run_task(t, ds, cfg) for t in tasks]


def _write_depth(ds: Path, rel: str, depth: np.ndarray, fsync: bool, stats: dict) -> None:
    from dataset.card import DepthStats

    store.write_depth(ds / rel, depth, fsync=fsync)
    stats[rel] = DepthStats.of(depth)


def _store_frame(ref: FrameRef | None, ds: Path, task: LeadTask, fsync: bool) -> str | None:
    """Store a camera frame as 8-bit RGB PNG, undistorted into `task.intrinsics` when those
    differ from the camera's (once: an existing file is complete)."""
    if ref is None:
        return None
    dest = ds / ref.stored
    if not dest.is_file():
        from rig.camera import undistort_image
        from rig.frames import read_image

        img = read_image(Path(ref.path), ref.bayer)
        if task.raw_intrinsics != task.intrinsics:
            img = undistort_image(img, task.raw_intrinsics, task.intrinsics)
        atomic_write(dest, store.encode_png(img), fsync=fsync)
    return ref.stored


def _neighbour(store_it: Callable[[], str | None]) -> str | None:
    """A neighbouring frame that cannot be read is left out (the sample keeps its own frame)."""
    try:
        return store_it()
    except (LeadError, OSError):
        return None


def _build_lead(task: LeadTask, ds: Path, cfg: BuildConfig, stats: dict) -> store.SampleRecord:
    p = cfg.partial
    if len(task.points_lidar) == 0:
        raise BuildError(
            f"{task.capture} {task.frame_name}: no LiDAR point in the {p.window_ms:g} ms window "
            "around the frame (recording gap, or the frame lies outside the recording)"
        )
    image = _store_frame(task.frame, ds, task, cfg.fsync)
    prev = _neighbour(lambda: _store_frame(task.prev, ds, task, cfg.fsync))
    nxt = _neighbour(lambda: _store_frame(task.next, ds, task, cfg.fsync))
    partial = rd.render_partial_depth(task.intrinsics, task.points_lidar, task.T_cam_lidar, p)
    quality: dict = {
        "neighbours_dropped": (task.prev is not None and prev is None)
        + (task.next is not None and nxt is None),
        "lidar_points": len(task.points_lidar),
        "lidar_ok": bool(task.lidar_ok),
        "lidar_covered": bool(task.lidar_covered),
        "partial_pixels": int((partial > 0).sum()),
    }
    travel = _neighbour_travel(task.travel_m, prev, nxt)
    partial_rel = f"partial/{task.sample_id}.tif"
    gt_rel = None
    if task.station is not None:
        gt, flags = _station_ground_truth(task, partial, cfg.ground_truth, cache=ds / STATION_CACHE)
        quality.update(flags)
        gt_rel = f"gt/{task.sample_id}.tif"
        _write_depth(ds, gt_rel, gt, cfg.fsync, stats)
    _write_depth(ds, partial_rel, partial, cfg.fsync, stats)
    return store.SampleRecord(
        id=task.sample_id,
        split=task.split,
        image=image,
        partial_depth=partial_rel,
        gt=gt_rel,
        prev_image=prev,
        next_image=nxt,
        intrinsics=store.IntrinsicsRecord.of(task.intrinsics),
        travel_m=travel,
        source=store.SourceRecord(
            kind="lead",
            capture=task.capture,
            frame=task.frame_name,
            station=None if task.station is None else task.station.name,
            timestamp_ns=int(task.timestamp_ns),
        ),
        quality=quality,
    )


@dataclass(frozen=True)
class _Scan:
    points: np.ndarray  # (N, 3) float64, scanner frame
    spacing: np.ndarray  # (N,) float32 metres
    view: rd.ScanView
    step_rad: float
    times_ns: np.ndarray | None  # (N,) int64 capture times, Unix ns (UTC), or None


def _scan_times(path: str, n_points: int) -> np.ndarray | None:
    """Capture times (N,) Unix ns of a LAS/LAZ scan's points (its `gps_time`, when the file
    declares adjusted standard GPS time), else None: other formats carry no standard time."""
    if Path(path).suffix.lower() not in (".las", ".laz"):
        return None
    import laspy

    try:
        las = laspy.read(path)
    except Exception:  # the scan itself was read: a time column that fails is just absent
        return None
    if "gps_time" not in las.point_format.dimension_names or len(las.points) != n_points:
        return None
    if las.header.global_encoding.gps_time_type != laspy.header.GpsTimeType.STANDARD:
        return None  # GPS week seconds: the week is unknown
    return adjusted_gps_to_unix_ns(np.asarray(las.gps_time))


def _load_scan(path: str, step_deg: float | None) -> _Scan:
    """A TLS scan with its point spacing, range image and point times."""
    from dataset.tls import read_tls

    pts = read_tls(path).points
    step = math.radians(step_deg) if step_deg else rd.estimate_angular_step(pts)
    times = _scan_times(path, len(pts))
    return _Scan(pts, rd.tls_point_spacing(pts, step), rd.ScanView.of(pts, step), step, times)


# --- what a station's still camera sees ------------------------------------------------------

# Bump when the station view's contents or their computation change: a resumed build must not
# reuse views cached by another version.
_VIEW_VERSION = 1
STATION_CACHE = Path(".cache") / "stations"  # under DS; cleared when a build starts and ends


@dataclass(frozen=True)
class StationView:
    """What the still camera of a station sees, the same for every frame of the station: the
    TLS render and its scanner-shadow check, the scan points behind the render with their
    capture times, and what moved in the station's frames. The costly part of a station
    sample, so it is computed once per station and shared by the workers (`DS/.cache`).

    rendered: (H, W) float32 metres, 0 = none (the TLS render); seen: (H, W) bool, what the
    scanner vouches for (all True when the check is off); pixel, z, times_ns: (M,) flat pixel,
    depth (metres, camera frame) and capture time (Unix ns) of the scan points in view, when
    the scan has point times and the motion check is on (else empty); motion_paths (K frames
    read), motion_times_ns (K,) LiDAR clock, moved (K, H, W) bool (`rd.motion_masks`).
    """

    rendered: np.ndarray
    seen: np.ndarray
    n_points: int
    has_times: bool
    pixel: np.ndarray
    z: np.ndarray
    times_ns: np.ndarray
    motion_paths: tuple[str, ...]
    motion_times_ns: np.ndarray
    moved: np.ndarray

    def to_bytes(self) -> bytes:
        """An .npz; the masks bit-packed (a 300-frame station at 1536x1024 is 59 MB, not 470)."""
        buf = io.BytesIO()
        np.savez(buf, rendered=self.rendered, seen=np.packbits(self.seen, axis=None),
                 n_points=self.n_points, has_times=self.has_times, pixel=self.pixel, z=self.z,
                 times_ns=self.times_ns, motion_paths=np.asarray(self.motion_paths, dtype=str),
                 motion_times_ns=self.motion_times_ns, moved=np.packbits(self.moved, axis=None),
                 moved_shape=np.asarray(self.moved.shape, np.int64))  # fmt: skip
        return buf.getvalue()

    @classmethod
    def from_file(cls, path: Path) -> StationView:
        with np.load(path, allow_pickle=False) as z:
            rendered = z["rendered"]
            shape = tuple(int(v) for v in z["moved_shape"])

            def unpack(bits: np.ndarray, sh: tuple[int, ...]) -> np.ndarray:
                return np.unpackbits(bits, count=math.prod(sh)).astype(bool).reshape(sh)

            return cls(
                rendered, unpack(z["seen"], rendered.shape), int(z["n_points"]),
                bool(z["has_times"]), z["pixel"], z["z"], z["times_ns"],
                tuple(str(p) for p in z["motion_paths"]), z["motion_times_ns"],
                unpack(z["moved"], shape),
            )  # fmt: skip


def _view_key(task: LeadTask, g: GroundTruthConfig) -> str:
    """The file name of a station's view: a digest of everything the view depends on."""
    st = task.station
    stat = os.stat(st.scan)
    T_cam_tls = np.ascontiguousarray(task.T_cam_lidar @ st.T_lidar_tls, dtype=np.float64)
    h = hashlib.sha1()
    for part in (_VIEW_VERSION, st.scan, stat.st_mtime_ns, stat.st_size, T_cam_tls.tobytes(),
                 task.intrinsics, task.raw_intrinsics, g.model_dump_json(), st.frames,
                 st.frame_times_ns, st.bayer):  # fmt: skip
        h.update(repr(part).encode() if not isinstance(part, bytes) else part)
    return f"{task.capture}-{st.name}-{h.hexdigest()[:16]}"


def _compute_view(task: LeadTask, g: GroundTruthConfig) -> StationView:
    st = task.station
    scan = _load_scan(st.scan, g.tls_angular_step_deg)
    T_cam_tls = np.ascontiguousarray(task.T_cam_lidar @ st.T_lidar_tls, dtype=np.float64)
    pts = transform_points(T_cam_tls, scan.points).astype(np.float32)
    res = rd.render_ground_truth(task.intrinsics, pts, scan.spacing, g)
    seen = np.ones(res.depth.shape, dtype=bool)
    if g.seen_through:
        seen = rd.seen_through(task.intrinsics, res.depth, scan.view, invert(T_cam_tls),
                               step_factor=g.seen_through_step)  # fmt: skip
    pixel, z, times = np.zeros(0, np.int32), np.zeros(0, np.float32), np.zeros(0, np.int64)
    paths: tuple[str, ...] = ()
    frame_times = np.zeros(0, np.int64)
    moved = np.zeros((0, *res.depth.shape), dtype=bool)
    if g.motion_mask:
        paths, frame_times, moved = _station_motion(task, g)
        if scan.times_ns is not None:
            pp = rd.project_to_pixels(task.intrinsics, pts, z_min=g.z_min_m, z_max=g.z_max_m)
            pixel, z, times = pp.pixel, pp.z, scan.times_ns[pp.source]
    return StationView(res.depth, seen, res.n_points, scan.times_ns is not None, pixel, z, times,
                       paths, frame_times, moved)  # fmt: skip


@functools.lru_cache(maxsize=2)
def _cached_view(path: str) -> StationView:  # the name holds the digest of the inputs
    return StationView.from_file(Path(path))


_MEMORY_VIEWS: dict[str, StationView] = {}  # without a cache folder (ground_truth_stages)


def station_view(task: LeadTask, g: GroundTruthConfig, cache: Path | None = None) -> StationView:
    """The view of the task's station: read from `cache` (a folder) when an earlier task put
    it there, else computed (and put there). Without `cache`, the last two stay in memory."""
    key = _view_key(task, g)
    if cache is None:
        if key not in _MEMORY_VIEWS:
            while len(_MEMORY_VIEWS) >= 2:
                _MEMORY_VIEWS.pop(next(iter(_MEMORY_VIEWS)))
            _MEMORY_VIEWS[key] = _compute_view(task, g)
        return _MEMORY_VIEWS[key]
    path = cache / f"{key}.npz"
    if path.is_file():
        try:
            return _cached_view(str(path))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            pass  # torn by a crash of the file system: made again
    view = _compute_view(task, g)
    # full disk, no permission: the other frames compute the view themselves
    with contextlib.suppress(OSError):
        atomic_write(path, view.to_bytes(), fsync=False)
    return view


def _station_ground_truth(
    task: LeadTask, partial: np.ndarray, g: GroundTruthConfig, stages: dict | None = None,
    cache: Path | None = None,
):  # fmt: skip
    """Ground truth of a station frame: TLS render -> the scanner's shadows -> moving objects
    (the live MEMS depth, then the station's camera frames). Returns (depth, quality flags);
    `stages`, when given, receives the depth (H, W) after each step under the step's name."""
    st = task.station
    view = station_view(task, g, cache)
    record = stages.__setitem__ if stages is not None else lambda *_: None
    gt = view.rendered
    record("rendered", gt)
    rendered = int((gt > 0).sum())
    unseen = int(((gt > 0) & ~view.seen).sum())
    gt = np.where(view.seen, gt, np.float32(0.0))
    record("seen_through", gt)
    moving = rd.dynamic_mask(
        partial, gt, rel_tolerance=g.dynamic_rel_tolerance,
        abs_tolerance_m=g.dynamic_abs_tolerance_m, dilate_px=g.dynamic_dilate_px,
    )  # fmt: skip
    dynamic = int((moving & (gt > 0)).sum())
    gt = rd.invalidate(gt, moving)
    record("dynamic", gt)
    moved = 0
    if g.motion_mask and task.frame.path in st.frames:
        mask = _motion(task, view, gt, g)
        moved = int((mask & (gt > 0)).sum())
        gt = rd.invalidate(gt, mask)
    record("motion", gt)
    flags = {
        "station": st.name,
        "station_verdict": st.verdict,
        "tls_points_in_view": view.n_points,
        "tls_point_times": view.has_times,
        "gt_rendered_pixels": rendered,
        "gt_unseen_pixels": unseen,
        "gt_dynamic_pixels": dynamic,
        "gt_moved_pixels": moved,
        "gt_pixels": int((gt > 0).sum()),
        "gt_coverage": round(float((gt > 0).mean()), 6),
    }
    return gt, flags


def ground_truth_stages(task: LeadTask, cfg: BuildConfig) -> dict[str, np.ndarray]:
    """The ground truth of a station sample step by step, as the build makes it: (H, W)
    float32 depth maps (metres, 0 = invalid) after "rendered" (the TLS render),
    "seen_through" (the scanner's shadows), "dynamic" (the live MEMS check) and "motion" (the
    station's camera frames; the sample's ground truth), and "partial" (the MEMS depth)."""
    if task.station is None:
        raise BuildError(f"{task.sample_id}: not a station sample, it has no ground truth")
    p = cfg.partial
    partial = rd.render_partial_depth(task.intrinsics, task.points_lidar, task.T_cam_lidar, p)
    stages: dict[str, np.ndarray] = {"partial": partial}
    _station_ground_truth(task, partial, cfg.ground_truth, stages)
    return stages


def _motion(task: LeadTask, view: StationView, gt: np.ndarray, g) -> np.ndarray:
    """Pixels (H, W) of a station frame that motion makes doubtful: what moves in this frame
    (the scan shows the street behind it), and the scan points taken while the camera saw
    something move at their pixel (the scan may hold the moving object itself). Without point
    times every pixel where anything moved during the station's frames is doubtful."""
    paths, moved = view.motion_paths, view.moved
    h, w = gt.shape
    now = (
        moved[paths.index(task.frame.path)] if task.frame.path in paths else np.zeros((h, w), bool)
    )
    if not view.has_times:
        held = moved.any(axis=0)
    else:
        depth = gt.reshape(-1)[view.pixel]
        # The points that make the ground truth: on its surface, not the ones it hides.
        on = (depth > 0) & (view.z <= depth * np.float32(1.0 + g.occlusion_threshold))
        held = rd.scanned_movers(view.pixel[on], view.times_ns[on], view.motion_times_ns, moved)
    out = now | held
    if g.motion_dilate_px > 0 and out.any():
        from scipy import ndimage

        out = ndimage.binary_dilation(out, structure=rd.disk(int(g.motion_dilate_px)))
    return out


def _station_motion(
    task: LeadTask, g: GroundTruthConfig
) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """(paths of the frames read, their times (K,) int64 on the LiDAR clock, and their
    `dataset.render.motion_masks` (K, H, W)) of a station's frames in the stored camera. A
    frame that cannot be read is left out."""
    from rig.camera import undistort_image
    from rig.frames import read_image

    st, raw, intr = task.station, task.raw_intrinsics, task.intrinsics
    images, times, used = [], [], []
    for path, t in zip(st.frames, st.frame_times_ns, strict=True):
        try:
            img = read_image(Path(path), st.bayer)
        except (LeadError, OSError):
            continue
        if raw != intr:
            img = undistort_image(img, raw, intr)
        images.append(img)
        times.append(t)
        used.append(path)
    if not images:
        return (), np.zeros(0, np.int64), np.zeros((0, intr.height, intr.width), dtype=bool)
    moved = rd.motion_masks(np.stack(images), abs_threshold=g.motion_abs_threshold,
                            rel_threshold=g.motion_rel_threshold)  # fmt: skip
    return tuple(used), np.asarray(times, dtype=np.int64), moved


@functools.lru_cache(maxsize=8)
def _kitti_calibration(date_dir: str) -> kt.KittiCalibration:
    return kt.KittiCalibration.from_folder(date_dir)


def _copy_image(src: Path | None, ds: Path, rel: str | None, fsync: bool) -> str | None:
    """Copy an image file as is, once it decodes (an existing copy is complete)."""
    if src is None or rel is None:
        return None
    if not (ds / rel).is_file():
        store.read_image(src)
        atomic_write(ds / rel, Path(src).read_bytes(), fsync=fsync)
    return rel


def _build_kitti(task: KittiTask, ds: Path, cfg: BuildConfig, stats: dict) -> store.SampleRecord:
    k = cfg.kitti
    f = task.frame
    calib = _kitti_calibration(str(f.date_dir))
    img = store.read_image(f.image)  # also checks that the image is readable
    height, width = img.shape[:2]
    if f.groundtruth is not None:
        gt, gt_kind = store.read_kitti_png(f.groundtruth), "improved"
        if gt.shape != (height, width):
            raise kt.KittiError(
                f"{f.groundtruth}: {gt.shape[::-1]} pixels, the image {width}x{height}"
            )
    elif f.velodyne is not None:
        velo = kt.read_velodyne(f.velodyne)
        gt, gt_kind = kt.project_velodyne(velo, calib.projection(f.cam), width, height), "velodyne"
    else:
        raise kt.KittiError(
            f"{f.drive} {f.frame}: neither improved ground truth nor a Velodyne scan"
        )
    K = calib.K(f.cam)
    size = (
        tuple(k.crop_size_px) if k.crop_size_px else kt.crop_size(K, width, height, k.crop_fov_deg)
    )
    size = (min(size[0], width), min(size[1], height))
    window = kt.crop_window(
        task.mode, width, height, size, rng=kt.sample_rng(k.seed, task.sample_id),
        random_shift=k.random_shift,
    )  # fmt: skip
    partial = kt.resample(gt, task.mode, window, stride=k.sparse_stride)
    image = _copy_image(f.image, ds, task.image, cfg.fsync)
    prev = _neighbour(lambda: _copy_image(f.prev_image, ds, task.prev, cfg.fsync))
    nxt = _neighbour(lambda: _copy_image(f.next_image, ds, task.next, cfg.fsync))
    travel = _neighbour_travel(task.travel_m, prev, nxt)
    partial_rel, gt_rel = f"partial/{task.sample_id}.tif", f"gt/{task.sample_id}.tif"
    _write_depth(ds, gt_rel, gt, cfg.fsync, stats)
    _write_depth(ds, partial_rel, partial, cfg.fsync, stats)
    intr = Intrinsics(width, height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    return store.SampleRecord(
        id=task.sample_id,
        split=task.split,
        image=image,
        partial_depth=partial_rel,
        gt=gt_rel,
        prev_image=prev,
        next_image=nxt,
        intrinsics=store.IntrinsicsRecord.of(intr),
        source=store.SourceRecord(kind="kitti", capture=f.drive, frame=f.frame),
        resampling=task.mode,
        travel_m=travel,
        quality={
            "neighbours_dropped": (task.prev is not None and prev is None)
            + (task.next is not None and nxt is None),
            "gt_kind": gt_kind,
            "window": ",".join(str(v) for v in window),
            "gt_pixels": int((gt > 0).sum()),
            "partial_pixels": int((partial > 0).sum()),
        },
    )


_BUILDERS: dict[type, Callable] = {LeadTask: _build_lead, KittiTask: _build_kitti}


# --- planning ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Plan:
    """The samples of the sources: their `ids`, and the tasks, produced lazily by `tasks`
    (captures stream their LiDAR recording once, in frame order). `notes`: what the planner
    left out and why."""

    ids: tuple[str, ...]
    tasks: Callable[[], Iterator[LeadTask | KittiTask]]
    notes: tuple[str, ...] = ()

    @property
    def total(self) -> int:
        return len(self.ids)


def _val_split(key: str, block: int, cfg: SplitConfig) -> str:
    if cfg.val_fraction <= 0:
        return "train"
    h = zlib.crc32(f"{cfg.seed}:{key}:{block}".encode()) / 2**32
    return "val" if h < cfg.val_fraction else "train"


def plan_kitti(root: str | Path, cfg: BuildConfig) -> Plan:
    """One sample per (split-file frame, mode); every left frame as train without split files."""
    root = Path(root)
    pairs = kt.frames_by_split(root, {s: Path(p) for s, p in cfg.kitti.split_files.items()})
    tasks: list[KittiTask] = []
    seen: set[str] = set()
    travel: dict[tuple[str, str, str], dict[str, tuple[float | None, float | None]]] = {}
    notes: list[str] = []

    def travel_of(f: kt.KittiFrame) -> tuple[float | None, float | None]:
        key = (f.date, f.drive, f.cam)
        if key not in travel:
            try:
                d = kt.drive_travel(f.drive_dir, f.cam)
            except kt.KittiError as err:  # as a capture's unreadable GNSS log: a note, not a stop
                notes.append(f"{err}: no travel distances for {f.date}/{f.drive} image_{f.cam}")
                d = {}
            travel[key] = {stem: _travel_pair(pair) for stem, pair in d.items()}
        return travel[key].get(f.frame, (None, None))

    def stored(path: Path | None, f: kt.KittiFrame) -> str | None:
        if path is None:
            return None
        return f"images/kitti/{f.drive}/image_{f.cam}/{path.name}"

    for split, f in pairs:
        for mode in cfg.kitti.modes:
            sid = store.check_sample_id(f"{f.drive}_{f.frame}_{f.cam}_{mode}")
            if sid in seen:
                continue  # a frame listed twice (in two split files) is built once
            seen.add(sid)
            tasks.append(KittiTask(sid, split, mode, f, stored(f.image, f), stored(f.prev_image, f),
                                   stored(f.next_image, f), travel_of(f)))  # fmt: skip
    blind = [f"{d}/{r} image_{c}" for (d, r, c), v in travel.items()
             if all(pair == (None, None) for pair in v.values())]  # fmt: skip
    if blind:
        notes.append(f"KITTI: {len(blind)} of {len(travel)} drive cameras have no OXTS speed or "
                     f"timestamps ({', '.join(blind[:3])}{', ...' if len(blind) > 3 else ''}): "
                     "no travel distances")  # fmt: skip
    return Plan(tuple(t.sample_id for t in tasks), lambda: iter(tasks), tuple(notes))


def plan_capture(
    capture_dir: str | Path,
    cfg: BuildConfig,
    calibration: CalibrationFile | None = None,
    *,
    skip: Callable[[str], bool] = lambda _id: False,
) -> Plan:
    """The samples of one rig capture. `calibration` (default: CAPTURE/calibration.yaml, through
    `load_calibration`) supplies the calibrated camera, T_cam_lidar and the accepted stations;
    without one the rig.yaml values are used and there are no test samples. `skip(id)`: samples
    already built (their LiDAR window is not shipped to a worker)."""
    from rig.capture import open_capture
    from rig.frames import FrameFolder

    cap = open_capture(capture_dir)
    name = store.check_sample_id(cap.root.resolve().name)
    frames = FrameFolder(cap.camera_frames, bayer=cap.rig.camera.bayer)
    calib = calibration if calibration is not None else load_calibration(cap.root)
    notes: list[str] = []
    if calib is None:
        notes.append(f"{name}: no {CALIBRATION_FILE}: rig.yaml's calibration, no test samples")
        intr, T_cl = cap.intrinsics, cap.T_cam_lidar
        entries, accepted = {}, {}
    else:
        (intr, T_cl), entries, accepted = calib.camera(), calib.stations, calib.accepted_stations()
    raw_intr = intr
    if cfg.undistort and intr.dist:
        from rig.camera import undistorted_intrinsics

        intr = undistorted_intrinsics(raw_intr)
    offset = int(cap.rig.camera.time_offset_ns)
    lidar_t = np.asarray(frames.timestamps_ns, np.int64) - offset
    travel = [_travel_pair(row) for row in _frame_travel(cap, lidar_t, name, notes)]
    station_of: dict[int, StationRef] = {}
    in_window = np.zeros(len(frames), dtype=bool)
    for spec in cap.rig.stations:
        inside = (lidar_t >= spec.window_ns[0]) & (lidar_t <= spec.window_ns[1])
        in_window |= inside
        entry = entries.get(spec.name)
        if entry is None:
            if calib is not None:
                notes.append(f"{name}: station {spec.name} not in the calibration: no test samples")
            continue
        if spec.name not in accepted:
            notes.append(f"{name}: station {spec.name} rejected by calibration ({entry.reason})")
            continue
        ref = StationRef(
            spec.name, str(cap.scan_path(spec.name)), accepted[spec.name], entry.verdict,
            tuple(str(frames.frame(int(i)).path) for i in np.flatnonzero(inside)),
            tuple(int(t) for t in lidar_t[inside]), frames.bayer,
        )  # fmt: skip
        for i in np.flatnonzero(inside):
            station_of[int(i)] = ref
    split_cfg = cfg.splits
    wanted: dict[int, tuple[str, str, StationRef | None]] = {}
    for i in range(len(frames)):
        stem = Path(frames.frame(i).path).stem
        if i in station_of:
            st = station_of[i]
            wanted[i] = (f"{name}_{st.name}_{stem}", "test", st)
        if in_window[i] and not split_cfg.station_frames_in_train:
            continue
        split = _val_split(name, i // split_cfg.val_block_frames, split_cfg)
        wanted.setdefault(i, (f"{name}_{stem}", split, None))
        if wanted[i][1] == "test":  # a station frame also kept for training
            wanted[-1 - i] = (f"{name}_{stem}", split, None)

    def ref(i: int) -> FrameRef | None:
        if not 0 <= i < len(frames):
            return None
        fr = frames.frame(i)
        return FrameRef(str(fr.path), f"images/{name}/{Path(fr.path).stem}.png", frames.bayer)

    def tasks() -> Iterator[LeadTask]:
        from rig.association import points_for_frames
        from rig.recording import open_recording

        p = cfg.partial
        window = int(p.window_ms * 1e6)
        with open_recording(cap.lidar_recording) as rec:
            stream = points_for_frames(rec, frames.timestamps_ns, window, int(p.max_offset_ms * 1e6),
                                       offset)  # fmt: skip
            for fp in stream:
                i = fp.index
                for key in (i, -1 - i):
                    if key not in wanted or skip(wanted[key][0]):
                        continue
                    sid, split, st = wanted[key]
                    yield LeadTask(
                        sample_id=store.check_sample_id(sid), split=split, capture=name,
                        frame=ref(i), prev=ref(i - 1), next=ref(i + 1),
                        frame_name=Path(frames.frame(i).path).stem,
                        timestamp_ns=int(fp.timestamp_ns), intrinsics=intr, raw_intrinsics=raw_intr,
                        T_cam_lidar=T_cl,
                        points_lidar=np.ascontiguousarray(fp.points.xyz, dtype=np.float32),
                        lidar_ok=fp.ok, lidar_covered=fp.covered, station=st,
                        travel_m=travel[i],
                    )  # fmt: skip
                if i >= max(wanted, default=-1):
                    break

    ids = tuple(store.check_sample_id(v[0]) for v in wanted.values())
    return Plan(ids, tasks, tuple(notes))


def _travel_pair(row) -> tuple[float | None, float | None]:
    """(2,) metres to the previous and the next frame, NaN = unknown -> the tuple the records
    hold, None where unknown."""
    return tuple(float(d) if np.isfinite(d) else None for d in row)


def _neighbour_travel(
    travel_m: tuple[float | None, float | None], prev: str | None, nxt: str | None
) -> tuple[float | None, float | None] | None:
    """A sample's `SampleRecord.travel_m`: a distance only towards a neighbour the sample kept
    (its image was copied), and None when neither is known."""
    pair = (travel_m[0] if prev else None, travel_m[1] if nxt else None)
    return None if pair == (None, None) else pair


def _frame_travel(cap, frame_utc_ns: np.ndarray, name: str, notes: list[str]) -> np.ndarray:
    """(F, 2) metres driven from frame i-1 to i and from i to i+1 (GNSS speed over ground
    integrated between the frames' times; the LiDAR clock is GNSS time), NaN where unknown.
    frame_utc_ns: (F,) int64 frame times on the LiDAR clock."""
    from rig.errors import SyncError
    from rig.nmea import read_speed_track, travelled_m

    out = np.full((len(frame_utc_ns), 2), np.nan)
    if cap.rig.gnss is None or len(frame_utc_ns) < 2:
        return out
    try:
        track = read_speed_track(cap.path(cap.rig.gnss.nmea))
    except SyncError as err:
        notes.append(f"{name}: {err}: no travel distances")
        return out
    step = travelled_m(track, frame_utc_ns[:-1], frame_utc_ns[1:])
    out[1:, 0] = step
    out[:-1, 1] = step
    if not np.isfinite(step).any():
        notes.append(f"{name}: no GNSS fix spans the camera frames: no travel distances")
    return out


# --- executors ---------------------------------------------------------------------------------


class _Wait:
    def __repr__(self) -> str:
        return "WAIT"


# Yielded by a task stream: nothing more can start until a pending task finishes.
WAIT = _Wait()


class Executor(Protocol):
    """Runs `run_batch` over batches (tuples of tasks) and yields the tasks' results as they
    finish (any order). The stream may yield `WAIT` while batches are pending: take no more
    until one of them finishes."""

    def run(self, tasks: Iterable, ds: str, cfg: BuildConfig) -> Iterator[TaskResult]: ...


_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _one_library_thread() -> None:
    """A pool worker's initializer: one OpenCV and one BLAS/OpenMP thread, whatever the
    environment was when the fork server started (another pool of the process may have)."""
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(limits=1)


# What every worker imports: a fork server loads it once, and the workers fork from it.
_WORKER_MODULES = ["dataset.build", "dataset.card", "dataset.tls", "rig.camera", "rig.geometry",
                   "cv2", "tifffile", "scipy.ndimage", "laspy"]  # fmt: skip


def _worker_context() -> multiprocessing.context.BaseContext:
    """A fork server where the platform has one, else spawn; never a plain fork (the parent may
    hold threads, e.g. a progress bar). Spawned workers import the stack each; forked from the
    server, which imports it once, they start at once: on 2 cores that is ~1 s of CPU a worker,
    3 % of the demo build."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(_WORKER_MODULES)
    return ctx


class LocalExecutor:
    """In-process for one worker; otherwise a pool of processes (`_worker_context`). At most
    `workers * in_flight` batches are pending, so LiDAR windows do not pile up in memory."""

    def __init__(self, workers: int, in_flight: int = 4, address: str | None = None) -> None:
        self.workers, self.in_flight = workers, in_flight

    def run(self, tasks: Iterable, ds: str, cfg: BuildConfig) -> Iterator[TaskResult]:
        if self.workers == 1:
            # one library thread, as in a pool worker: a worker is one core. The BLAS/OpenMP
            # threads bought the in-process worker 5 % of speed for 26 % more CPU (demo capture:
            # 3.40 samples/s on 1.26 cores against 3.24 on 0.99), spinning while they wait.
            import cv2
            from threadpoolctl import threadpool_limits

            saved_cv = cv2.getNumThreads()
            cv2.setNumThreads(1)
            try:
                with threadpool_limits(limits=1):
                    for batch in tasks:
                        if batch is WAIT:  # each task finished before the next was taken
                            raise BuildError("the task stream waits, with no task pending")
                        for t in batch:
                            yield run_task(t, ds, cfg)
            finally:
                cv2.setNumThreads(saved_cv)
            return
        # one library thread per worker: OpenMP/BLAS (read from the environment when a worker's
        # process loads them) and OpenCV would otherwise each take every core, and N workers
        # oversubscribe the machine N times over
        saved = {k: os.environ.get(k) for k in (*_THREAD_VARS, "PYTHONPATH")}
        os.environ.update(dict.fromkeys(_THREAD_VARS, "1"))
        # Python 3.11's fork server ignores the parent's sys.path: hand it over as PYTHONPATH,
        # or a project run from a checkout (sys.path.insert) would not import in the workers
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        ctx = _worker_context()
        pool = cf.ProcessPoolExecutor(
            max_workers=self.workers, mp_context=ctx, initializer=_one_library_thread
        )
        try:
            pending: set[cf.Future] = set()
            it = iter(tasks)
            limit = self.workers * self.in_flight
            exhausted = False
            while pending or not exhausted:
                while not exhausted and len(pending) < limit:
                    t = next(it, None)
                    if t is None:
                        exhausted = True
                    elif t is WAIT:
                        break
                    else:
                        pending.add(pool.submit(run_batch, t, ds, cfg))
                if not pending:
                    if not exhausted:
                        raise BuildError("the task stream waits, with no task pending")
                    break
                done, pending = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                for fut in done:
                    yield from fut.result()
        except cf.process.BrokenProcessPool:
            raise BuildError(
                "a worker process died (killed, out of memory, or the main script lacks the "
                "`if __name__ == '__main__':` guard that spawned workers need)"
            ) from None
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


class RayExecutor:
    """The same `run_batch` as Ray remote calls (a cluster at `address`, or a local instance
    with `workers` CPUs); at most `workers * in_flight` calls are pending."""

    def __init__(self, workers: int, in_flight: int = 4, address: str | None = None) -> None:
        try:
            import ray
        except ImportError as err:
            raise BuildError(f"executor 'ray' needs the ray package ({err})") from None
        self.ray = ray
        self.workers, self.in_flight, self.address = workers, in_flight, address

    def run(self, tasks: Iterable, ds: str, cfg: BuildConfig) -> Iterator[TaskResult]:
        ray = self.ray
        started = False
        if not ray.is_initialized():
            kwargs = {"address": self.address} if self.address else {"num_cpus": self.workers}
            ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
            started = True
        try:
            remote = ray.remote(num_cpus=1)(run_batch)
            cfg_ref = ray.put(cfg)
            pending: list = []
            it = iter(tasks)
            exhausted = False
            limit = self.workers * self.in_flight
            while pending or not exhausted:
                while not exhausted and len(pending) < limit:
                    t = next(it, None)
                    if t is None:
                        exhausted = True
                    elif t is WAIT:
                        break
                    else:
                        pending.append(remote.remote(t, ds, cfg_ref))
                if not pending:
                    if not exhausted:
                        raise BuildError("the task stream waits, with no task pending")
                    break
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    yield from ray.get(ref)
        finally:
            if started:
                ray.shutdown()


EXECUTORS: dict[str, type] = {"local": LocalExecutor, "ray": RayExecutor}


# --- the build ---------------------------------------------------------------------------------


class StationGate:
    """Runs the first frame of each station alone: it computes the station's view (the costly,
    shared part of its samples, `StationView`) and caches it, and the station's other frames,
    held back until it finishes, read it instead of each worker computing it anew. The other
    tasks flow past the held ones, and the stream is read `lookahead` tasks ahead so that a
    station's first frame starts early, while there is other work for the other workers; at
    most `max_held` tasks wait (each carries its LiDAR window). A first frame that fails hands
    the lead to the station's next frame. Yields batches (tuples) of up to `batch` consecutive
    tasks, a station's first frame alone, and `WAIT`; call `finished(sample_id, ok)` for each
    result."""

    def __init__(
        self, tasks: Iterable, lookahead: int = 64, batch: int = 8, max_held: int = 256
    ) -> None:
        self._tasks, self._lookahead = tasks, max(int(lookahead), 1)
        self._batch, self._max_held = max(int(batch), 1), max(int(max_held), 1)
        self._leaders: dict[str, str] = {}  # sample id of a station's first task -> station
        self._held: dict[str, deque] = {}  # station -> its tasks waiting for the first one
        self._n_held = 0
        self._open: set[str] = set()  # stations whose view is there (or failed to be made)
        self._ready: deque = deque()  # released tasks; a new leader (a 1-tuple) goes first

    def finished(self, sample_id: str, ok: bool = True) -> None:
        key = self._leaders.pop(sample_id, None)
        if key is None:
            return
        held = self._held.pop(key)
        self._n_held -= len(held)
        if ok or not held:
            self._open.add(key)
            self._ready.extend(held)
            return
        # the view may not have been made: the next frame leads, the rest still wait
        lead = held.popleft()
        self._leaders[lead.sample_id] = key
        self._held[key] = held
        self._n_held += len(held)
        self._ready.appendleft((lead,))

    def __iter__(self) -> Iterator:
        it = iter(self._tasks)
        ahead: deque = deque()  # tasks read ahead, free to run
        exhausted = False
        while True:
            while not exhausted and len(ahead) < self._lookahead and self._n_held < self._max_held:
                t = next(it, None)
                if t is None:
                    exhausted = True
                    break
                st = getattr(t, "station", None)
                key = None if st is None else f"{t.capture}/{st.name}"
                if key is None or key in self._open:
                    ahead.append(t)
                elif key in self._held:
                    self._held[key].append(t)
                    self._n_held += 1
                else:
                    self._leaders[t.sample_id] = key
                    self._held[key] = deque()
                    yield (t,)
            if self._ready and isinstance(self._ready[0], tuple):
                yield self._ready.popleft()
            elif self._ready:
                yield self._take(self._ready)
            elif ahead:
                yield self._take(ahead)
            elif self._held:
                yield WAIT
            else:
                return

    def _take(self, queue: deque) -> tuple:
        out = []
        while queue and len(out) < self._batch and not isinstance(queue[0], tuple):
            out.append(queue.popleft())
        return tuple(out)


@dataclass(frozen=True)
class BuildSummary:
    """What a build did. failures: (sample id, error) of the samples that could not be built."""

    out: Path
    planned: int
    built: int
    skipped: int
    failed: int
    failures: tuple[tuple[str, str], ...]
    splits: dict[str, int]
    seconds: float
    notes: tuple[str, ...] = ()
    task_seconds: float = 0.0

    @property
    def samples_per_s(self) -> float:
        return self.built / self.seconds if self.seconds > 0 else 0.0


def _clear_station_cache(ds: Path) -> None:
    shutil.rmtree(ds / STATION_CACHE, ignore_errors=True)
    with contextlib.suppress(OSError):
        (ds / STATION_CACHE.parent).rmdir()  # only when nothing else is in it


_CARD_STATS_MAX = 100_000  # depth maps whose card figures the build keeps (others are read)

Progress = Callable[[str, int, int, TaskResult | None], None]  # (stage, done, total, result)


def build_dataset(
    out: str | Path,
    *,
    captures: Sequence[str | Path] = (),
    kitti: str | Path | None = None,
    cfg: BuildConfig | None = None,
    calibrations: dict[str, CalibrationFile] | None = None,
    progress: Progress | None = None,
) -> BuildSummary:
    """Build (or resume) the dataset in `out` from rig captures and/or a KITTI raw tree.

    calibrations: {capture folder: CalibrationFile} to use instead of the captures'
    calibration.yaml (tests, or a calibration kept elsewhere). progress(stage, done, total,
    result) is called as samples finish ("build") and for the final steps ("finish").
    """
    if not captures and kitti is None:
        raise BuildError("nothing to build: give capture folders and/or a KITTI root")
    cfg = cfg or BuildConfig()
    t0 = time.perf_counter()
    out = store.init_dataset(out)
    remove_stale_temporaries(out)
    # Views left by a killed build are not trusted: a station's frame files may have changed
    # since. Remaking them costs a resume one view per station.
    _clear_station_cache(out)
    report = progress or (lambda *a: None)
    with store.ManifestWriter(out) as manifest:
        done_ids = {r.id for r in store.complete_records(out, store.read_manifest(out))}
        plans = []
        if kitti is not None:
            plans.append(plan_kitti(kitti, cfg))
        for c in captures:
            calib = None if calibrations is None else calibrations.get(str(c))
            plans.append(plan_capture(c, cfg, calib, skip=done_ids.__contains__))
        planned = {i for p in plans for i in p.ids}
        if len(planned) != sum(p.total for p in plans):
            seen: set[str] = set()
            dup = next(i for p in plans for i in p.ids if i in seen or seen.add(i))
            raise BuildError(
                f"sample id {dup!r} comes from two sources (two captures with the same folder "
                "name?): sample ids must be unique"
            )
        to_run = planned - done_ids
        total, skipped = len(planned), len(planned) - len(to_run)

        def todo() -> Iterator:
            for p in plans:
                for t in p.tasks():
                    if t.sample_id in to_run:
                        yield t

        executor = EXECUTORS[cfg.executor](cfg.workers, cfg.in_flight_per_worker, cfg.ray_address)
        built, failures, task_s = 0, [], 0.0
        stats: dict = {}  # for the card; a few hundred bytes a map, so only so many
        report("build", 0, len(to_run), None)
        gate = StationGate(todo())
        for res in executor.run(gate, str(out), cfg):
            gate.finished(res.sample_id, ok=res.record is not None)
            task_s += res.seconds
            if res.record is not None and not store.complete_records(out, [res.record]):
                res = TaskResult(res.sample_id, None, "files missing after the task", res.seconds)
            if res.record is None:
                failures.append((res.sample_id, res.error or "unknown error"))
            else:
                manifest.append(res.record)
                built += 1
                if len(stats) < _CARD_STATS_MAX:
                    stats.update(res.stats)
            report("build", built + len(failures), len(to_run), res)
        report("finish", 0, 1, None)
        records = sorted(store.complete_records(out, store.read_manifest(out)), key=lambda r: r.id)
        manifest.rewrite(records)
        counts = store.write_splits(out, records)
    _clear_station_cache(out)
    from dataset import card

    card.write_card(
        out, records, pictures=cfg.card.pictures, histogram_samples=cfg.card.histogram_samples,
        stats=stats,
    )  # fmt: skip
    report("finish", 1, 1, None)
    return BuildSummary(
        out=out, planned=total, built=built, skipped=skipped, failed=len(failures),
        failures=tuple(failures), splits=counts, seconds=time.perf_counter() - t0,
        notes=tuple(n for p in plans for n in p.notes), task_seconds=task_s,
    )  # fmt: skip
