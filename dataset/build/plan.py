"""What a build makes: one task per sample, planned from the sources.

Rig captures: every camera frame of a drive is a train (or val) sample with its neighbours t-1
and t+1; the frames in an accepted TLS station's window are test samples with ground truth
(and train samples too with `splits.station_frames_in_train`). The tasks carry the MEMS points
of each frame's window, read in one pass over the LiDAR recording, in frame order.
KITTI raw drives: one sample per (frame, resampling mode), split by the split files.

Tasks are plain picklable records, so any executor can ship them to a worker.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataset import kitti, store
from dataset.build.config import BuildConfig, SplitConfig
from dataset.calibration import calibration_file
from dataset.calibration.calibration_file import CALIBRATION_FILE, CalibrationFile, StationEntry
from rig.association import points_for_frames
from rig.camera import Intrinsics, undistorted_intrinsics
from rig.capture import Capture, open_capture
from rig.errors import SyncError
from rig.frames import Frame
from rig.nmea import travelled_m

Travel = tuple[float | None, float | None]  # metres driven t-1 -> t and t -> t+1, None: unknown


# --- tasks ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class FrameRef:
    """A camera frame to store: its source (a file or a bag message, `rig.frames.Frame`), and
    where it goes in DS."""

    frame: Frame
    stored: str  # relative to DS

    @property
    def path(self) -> str:
        """The source frame's key (its file, or its place in a bag)."""
        return self.frame.key


@dataclass(frozen=True)
class StationRef:
    """An accepted station: its scan, `T_lidar_tls` (4, 4), and the camera frames of its
    window (their sources, Bayer pattern), which show what moved during the scan."""

    name: str
    scan: str
    T_lidar_tls: np.ndarray
    verdict: str = ""
    frames: tuple[Frame, ...] = ()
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
    travel_m: Travel = (None, None)  # GNSS speed over ground between the frames' times

    @property
    def station_key(self) -> str | None:
        """The station of the frame, unique across captures (None: a drive frame)."""
        return None if self.station is None else f"{self.capture}/{self.station.name}"


@dataclass(frozen=True)
class KittiTask:
    """One KITTI sample: a frame and a resampling mode."""

    sample_id: str
    split: str
    mode: str
    frame: kitti.KittiFrame
    image: str  # stored paths, relative to DS
    prev: str | None
    next: str | None
    travel_m: Travel = (None, None)  # OXTS speed between the frames' times

    @property
    def station_key(self) -> None:
        """KITTI frames belong to no station."""
        return None


Task = LeadTask | KittiTask


# --- planning -------------------------------------------------------------------------------


def load_calibration(capture_root: str | Path) -> CalibrationFile | None:
    """CAPTURE/calibration.yaml (lead-calibrate's output), or None when the capture has none."""
    path = Path(capture_root) / CALIBRATION_FILE
    return calibration_file.load(path) if path.is_file() else None


@dataclass(frozen=True)
class Plan:
    """The samples of the sources: their `ids`, and the tasks, produced lazily by `tasks`
    (captures stream their LiDAR recording once, in frame order). `notes`: what the planner
    left out and why."""

    ids: tuple[str, ...]
    tasks: Callable[[], Iterator[Task]]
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
    pairs = kitti.frames_by_split(root, {s: Path(p) for s, p in cfg.kitti.split_files.items()})
    tasks: list[KittiTask] = []
    seen: set[str] = set()
    travel: dict[tuple[str, str, str], dict[str, Travel]] = {}
    notes: list[str] = []

    def travel_of(f: kitti.KittiFrame) -> Travel:
        key = (f.date, f.drive, f.cam)
        if key not in travel:
            try:
                d = kitti.drive_travel(f.drive_dir, f.cam)
            except (
                kitti.KittiError
            ) as err:  # as a capture's unreadable GNSS log: a note, not a stop
                notes.append(f"{err}: no travel distances for {f.date}/{f.drive} image_{f.cam}")
                d = {}
            travel[key] = {stem: _travel_pair(pair) for stem, pair in d.items()}
        return travel[key].get(f.frame, (None, None))

    def stored(path: Path, f: kitti.KittiFrame) -> str:
        return f"images/kitti/{f.drive}/image_{f.cam}/{path.name}"

    def stored_neighbour(path: Path | None, f: kitti.KittiFrame) -> str | None:
        return None if path is None else stored(path, f)

    for split, f in pairs:
        for mode in cfg.kitti.modes:
            sid = store.check_sample_id(f"{f.drive}_{f.frame}_{f.cam}_{mode}")
            if sid in seen:
                continue  # a frame listed twice (in two split files) is built once
            seen.add(sid)
            tasks.append(KittiTask(sid, split, mode, f, stored(f.image, f),
                                   stored_neighbour(f.prev_image, f),
                                   stored_neighbour(f.next_image, f), travel_of(f)))  # fmt: skip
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
    cap = open_capture(capture_dir)
    name = store.check_sample_id(cap.root.resolve().name)
    frames = cap.frames()
    calib = calibration if calibration is not None else load_calibration(cap.root)
    notes: list[str] = []
    entries: dict[str, StationEntry] = {}
    accepted: dict[str, np.ndarray] = {}
    if calib is None:
        notes.append(f"{name}: no {CALIBRATION_FILE}: rig.yaml's calibration, no test samples")
        intr, T_cl = cap.intrinsics, cap.T_cam_lidar
    else:
        (intr, T_cl), entries, accepted = calib.camera(), calib.stations, calib.accepted_stations()
    raw_intr = intr
    where = "rig.yaml's camera.intrinsics are" if calib is None else f"{CALIBRATION_FILE} is"
    frames.check_size((raw_intr.width, raw_intr.height), f"{where} for")
    with cap.open_lidar():
        pass  # a recording that does not open is refused before the build writes anything
    if cfg.undistort and intr.dist:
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
        station = StationRef(
            spec.name, str(cap.scan_path(spec.name)), accepted[spec.name], entry.verdict,
            tuple(frames.frame(int(i)) for i in np.flatnonzero(inside)),
            tuple(int(t) for t in lidar_t[inside]), frames.bayer,
        )  # fmt: skip
        for k in np.flatnonzero(inside):
            station_of[int(k)] = station
    split_cfg = cfg.splits
    wanted: dict[int, tuple[str, str, StationRef | None]] = {}
    for i in range(len(frames)):
        stem = frames.frame(i).stem
        if i in station_of:
            st = station_of[i]
            wanted[i] = (f"{name}_{st.name}_{stem}", "test", st)
        if in_window[i] and not split_cfg.station_frames_in_train:
            continue
        split = _val_split(name, i // split_cfg.val_block_frames, split_cfg)
        wanted.setdefault(i, (f"{name}_{stem}", split, None))
        if wanted[i][1] == "test":  # a station frame also kept for training
            wanted[-1 - i] = (f"{name}_{stem}", split, None)

    def frame_ref(i: int) -> FrameRef:
        frame = frames.frame(i)
        return FrameRef(frame, f"images/{name}/{frame.stem}.png")

    def neighbour(i: int) -> FrameRef | None:
        return frame_ref(i) if 0 <= i < len(frames) else None

    def tasks() -> Iterator[LeadTask]:
        p = cfg.partial
        window = int(p.window_ms * 1e6)
        with cap.open_lidar() as rec:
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
                        frame=frame_ref(i), prev=neighbour(i - 1), next=neighbour(i + 1),
                        frame_name=frames.frame(i).stem,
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


def _travel_pair(row: Sequence[float] | np.ndarray) -> Travel:
    """(2,) metres to the previous and the next frame, NaN = unknown -> the pair the records
    hold, None where unknown."""
    before, after = (float(d) if np.isfinite(d) else None for d in row)
    return before, after


def _frame_travel(
    cap: Capture, frame_utc_ns: np.ndarray, name: str, notes: list[str]
) -> np.ndarray:
    """(F, 2) metres driven from frame i-1 to i and from i to i+1 (GNSS speed over ground
    integrated between the frames' times; the LiDAR clock is GNSS time), NaN where unknown.
    frame_utc_ns: (F,) int64 frame times on the LiDAR clock."""
    out = np.full((len(frame_utc_ns), 2), np.nan)
    if cap.rig.gnss is None or len(frame_utc_ns) < 2:
        return out
    try:
        track = cap.speed_track()
    except SyncError as err:
        notes.append(f"{name}: {err}: no travel distances")
        return out
    step = travelled_m(track, frame_utc_ns[:-1], frame_utc_ns[1:])
    out[1:, 0] = step
    out[:-1, 1] = step
    if not np.isfinite(step).any():
        notes.append(f"{name}: no GNSS fix spans the camera frames: no travel distances")
    return out
