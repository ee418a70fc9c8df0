"""A station's view and the ground truth of its frames.

What the still camera of a station sees is the same for every frame of the station
(`StationView`: the TLS render, the scanner-shadow check, the scan points in view with their
capture times, what moved in the station's frames). It is the costly part of a station sample,
so the first frame of a station computes it and leaves it in DS/.cache (`station_view_of`); the
`StationGate` holds the station's other frames back until then, and they read it. The cache is
cleared when a build starts and ends (`clear_station_cache`).

A frame's ground truth (`station_ground_truth`) is the view's render, less the scanner's
shadows, what the live MEMS depth disagrees with, and what moved (`dataset.render.masks`).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import io
import math
import os
import shutil
import zipfile
from collections import deque
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from dataset import store
from dataset.build.config import BuildConfig
from dataset.build.plan import LeadTask, StationRef, Task
from dataset.errors import BuildError
from dataset.render import (
    GroundTruthConfig,
    ScanView,
    disk,
    dynamic_mask,
    estimate_angular_step,
    invalidate,
    motion_masks,
    project_to_pixels,
    render_ground_truth,
    render_partial_depth,
    scanned_movers,
    seen_through,
    tls_point_spacing,
)
from dataset.tls import read_tls
from rig.camera import undistort_image
from rig.errors import LeadError
from rig.files import atomic_write
from rig.geometry import invert, transform_points
from rig.timebase import adjusted_gps_to_unix_ns

# --- the scan -------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Scan:
    points: np.ndarray  # (N, 3) float64, scanner frame
    spacing: np.ndarray  # (N,) float32 metres
    view: ScanView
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
    pts = read_tls(path).points
    step = math.radians(step_deg) if step_deg else estimate_angular_step(pts)
    times = _scan_times(path, len(pts))
    return _Scan(pts, tls_point_spacing(pts, step), ScanView.of(pts, step), step, times)


# --- the view ---------------------------------------------------------------------------------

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
    read), motion_times_ns (K,) LiDAR clock, moved (K, H, W) bool (`dataset.render.masks.motion_masks`).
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
        """An .npz; the masks bit-packed (a long station's motion masks are hundreds of MB as
        bytes)."""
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
            seen_shape = tuple(int(v) for v in rendered.shape)

            def unpack(bits: np.ndarray, sh: tuple[int, ...]) -> np.ndarray:
                return np.unpackbits(bits, count=math.prod(sh)).astype(bool).reshape(sh)

            return cls(
                rendered, unpack(z["seen"], seen_shape), int(z["n_points"]),
                bool(z["has_times"]), z["pixel"], z["z"], z["times_ns"],
                tuple(str(p) for p in z["motion_paths"]), z["motion_times_ns"],
                unpack(z["moved"], shape),
            )  # fmt: skip


def _station_of(task: LeadTask) -> StationRef:
    if task.station is None:
        raise BuildError(f"{task.sample_id}: not a station sample, it has no ground truth")
    return task.station


def _view_key(task: LeadTask, g: GroundTruthConfig) -> str:
    """The file name of a station's view: a digest of everything the view depends on."""
    st = _station_of(task)
    stat = os.stat(st.scan)
    T_cam_tls = np.ascontiguousarray(task.T_cam_lidar @ st.T_lidar_tls, dtype=np.float64)
    h = hashlib.sha1()
    for part in (_VIEW_VERSION, st.scan, stat.st_mtime_ns, stat.st_size, T_cam_tls.tobytes(),
                 task.intrinsics, task.raw_intrinsics, g.model_dump_json(), st.frames,
                 st.frame_times_ns, st.bayer):  # fmt: skip
        h.update(repr(part).encode() if not isinstance(part, bytes) else part)
    return f"{task.capture}-{st.name}-{h.hexdigest()[:16]}"


def _compute_view(task: LeadTask, g: GroundTruthConfig) -> StationView:
    st = _station_of(task)
    scan = _load_scan(st.scan, g.tls_angular_step_deg)
    T_cam_tls = np.ascontiguousarray(task.T_cam_lidar @ st.T_lidar_tls, dtype=np.float64)
    pts = transform_points(T_cam_tls, scan.points).astype(np.float32)
    res = render_ground_truth(task.intrinsics, pts, scan.spacing, g)
    seen = np.ones(res.depth.shape, dtype=bool)
    if g.seen_through:
        seen = seen_through(task.intrinsics, res.depth, scan.view, invert(T_cam_tls),
                               step_factor=g.seen_through_step)  # fmt: skip
    pixel, z, times = np.zeros(0, np.int32), np.zeros(0, np.float32), np.zeros(0, np.int64)
    paths: tuple[str, ...] = ()
    frame_times = np.zeros(0, np.int64)
    moved = np.zeros((0, *res.depth.shape), dtype=bool)
    if g.motion_mask:
        paths, frame_times, moved = _station_motion(task, g)
        if scan.times_ns is not None:
            pp = project_to_pixels(task.intrinsics, pts, z_min=g.z_min_m, z_max=g.z_max_m)
            pixel, z, times = pp.pixel, pp.z, scan.times_ns[pp.source]
    return StationView(res.depth, seen, res.n_points, scan.times_ns is not None, pixel, z, times,
                       paths, frame_times, moved)  # fmt: skip


@functools.lru_cache(maxsize=2)
def _cached_view(path: str) -> StationView:  # the name holds the digest of the inputs
    return StationView.from_file(Path(path))


_MEMORY_VIEWS: dict[str, StationView] = {}  # without a cache folder (ground_truth_stages)


def station_view_of(task: LeadTask, g: GroundTruthConfig, cache: Path | None = None) -> StationView:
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


def station_ground_truth(
    task: LeadTask,
    partial: np.ndarray,
    g: GroundTruthConfig,
    stages: dict[str, np.ndarray] | None = None,
    cache: Path | None = None,
) -> tuple[np.ndarray, store.QualityFlags]:
    """Ground truth of a station frame: TLS render -> the scanner's shadows -> moving objects
    (the live MEMS depth, then the station's camera frames). Returns (depth (H, W) float32
    metres, 0 = invalid; the sample's quality flags); `stages`, when given, receives the depth
    after each step under the step's name. cache: the folder of station views (None: memory)."""
    st = _station_of(task)
    view = station_view_of(task, g, cache)

    def record(step: str, depth: np.ndarray) -> None:
        if stages is not None:
            stages[step] = depth

    gt = view.rendered
    record("rendered", gt)
    rendered = int((gt > 0).sum())
    unseen = int(((gt > 0) & ~view.seen).sum())
    gt = np.where(view.seen, gt, np.float32(0.0))
    record("seen_through", gt)
    moving = dynamic_mask(
        partial, gt, rel_tolerance=g.dynamic_rel_tolerance,
        abs_tolerance_m=g.dynamic_abs_tolerance_m, dilate_px=g.dynamic_dilate_px,
    )  # fmt: skip
    dynamic = int((moving & (gt > 0)).sum())
    gt = invalidate(gt, moving)
    record("dynamic", gt)
    moved = 0
    if g.motion_mask and task.frame.frame in st.frames:
        mask = _motion(task, view, gt, g)
        moved = int((mask & (gt > 0)).sum())
        gt = invalidate(gt, mask)
    record("motion", gt)
    flags: store.QualityFlags = {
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
    _station_of(task)
    partial = render_partial_depth(
        task.intrinsics, task.points_lidar, task.T_cam_lidar, cfg.partial
    )
    stages: dict[str, np.ndarray] = {"partial": partial}
    station_ground_truth(task, partial, cfg.ground_truth, stages)
    return stages


def _motion(task: LeadTask, view: StationView, gt: np.ndarray, g: GroundTruthConfig) -> np.ndarray:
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
        held = scanned_movers(view.pixel[on], view.times_ns[on], view.motion_times_ns, moved)
    out = now | held
    if g.motion_dilate_px > 0 and out.any():
        out = ndimage.binary_dilation(out, structure=disk(int(g.motion_dilate_px)))
    return out


def _station_motion(
    task: LeadTask, g: GroundTruthConfig
) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """(paths of the frames read, their times (K,) int64 on the LiDAR clock, and their
    `dataset.render.masks.motion_masks` (K, H, W)) of a station's frames in the stored camera.
    A frame that cannot be read is left out."""
    st, raw, intr = _station_of(task), task.raw_intrinsics, task.intrinsics
    images: list[np.ndarray] = []
    times: list[int] = []
    used: list[str] = []
    for frame, t in zip(st.frames, st.frame_times_ns, strict=True):
        try:
            img = frame.image()
        except (LeadError, OSError):
            continue
        if raw != intr:
            img = undistort_image(img, raw, intr)
        images.append(img)
        times.append(t)
        used.append(frame.key)
    if not images:
        return (), np.zeros(0, np.int64), np.zeros((0, intr.height, intr.width), dtype=bool)
    moved = motion_masks(np.stack(images), abs_threshold=g.motion_abs_threshold,
                            rel_threshold=g.motion_rel_threshold)  # fmt: skip
    return tuple(used), np.asarray(times, dtype=np.int64), moved


def clear_station_cache(ds: Path) -> None:
    """Remove DS's station views (and DS/.cache, when nothing else is in it)."""
    shutil.rmtree(ds / STATION_CACHE, ignore_errors=True)
    with contextlib.suppress(OSError):
        (ds / STATION_CACHE.parent).rmdir()  # only when nothing else is in it


# --- the gate -------------------------------------------------------------------------------


class Wait:
    """The type of `WAIT`, yielded by a task stream (the gate): nothing more can start until a
    pending task finishes."""

    def __repr__(self) -> str:
        return "WAIT"


WAIT = Wait()
Batch = tuple[Task, ...]  # consecutive tasks, run by one worker in a row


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
        self, tasks: Iterable[Task], lookahead: int = 64, batch: int = 8, max_held: int = 256
    ) -> None:
        self._tasks, self._lookahead = tasks, max(int(lookahead), 1)
        self._batch, self._max_held = max(int(batch), 1), max(int(max_held), 1)
        self._leaders: dict[str, str] = {}  # sample id of a station's first task -> station
        self._held: dict[str, deque[Task]] = {}  # station -> its tasks waiting for the first one
        self._n_held = 0
        self._open: set[str] = set()  # stations whose view is there (or failed to be made)
        # released tasks; a new leader (a 1-tuple) goes first
        self._ready: deque[Task | Batch] = deque()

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

    def __iter__(self) -> Iterator[Batch | Wait]:
        it = iter(self._tasks)
        ahead: deque[Task | Batch] = deque()  # tasks read ahead, free to run
        exhausted = False
        while True:
            while not exhausted and len(ahead) < self._lookahead and self._n_held < self._max_held:
                t = next(it, None)
                if t is None:
                    exhausted = True
                    break
                key = t.station_key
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
                lead = self._ready.popleft()
                assert isinstance(lead, tuple)
                yield lead
            elif self._ready:
                yield self._take(self._ready)
            elif ahead:
                yield self._take(ahead)
            elif self._held:
                yield WAIT
            else:
                return

    def _take(self, queue: deque[Task | Batch]) -> Batch:
        out: list[Task] = []
        while queue and len(out) < self._batch and not isinstance(queue[0], tuple):
            task = queue.popleft()
            assert not isinstance(task, tuple)
            out.append(task)
        return tuple(out)
