"""`lead-calibrate`'s pipeline: per TLS station of a capture, the MEMS points of its window are
accumulated, registered to its scan and judged; then, optionally, `T_cam_lidar` is refined from
the accepted stations' frames (`dataset.calibration.extrinsic`). Nothing is written here
(`dataset.calibration.outputs` writes calibration.yaml and the QA pictures).

    run = calibrate("CAPTURE", CalibrateConfig())      # nothing written yet
    write_outputs(run)                                  # calibration.yaml + qa/*.png, atomically

Steps per station: window (rig.yaml's, or the detected still interval) -> accumulate (static,
or deskewed with KISS-ICP odometry) -> read the scan -> align (initial guess, fallback to global
registration) -> quality -> verdict.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dataset.calibration.accumulate import (
    Accumulated,
    WindowData,
    accumulate,
    collect,
    detect_still_windows,
    pick_window,
)
from dataset.calibration.config import AccumulateConfig, CalibrateConfig
from dataset.calibration.extrinsic import EdgeFrame, MiFrame, Refinement, prepare, refine
from dataset.calibration.registration import Alignment, align
from dataset.errors import StationError
from dataset.tls import TlsScan, read_tls
from rig.camera import Intrinsics
from rig.capture import Capture, open_capture
from rig.geometry import transform_points

CalibrationCallback = Callable[[str, str], None]  # (station, or "*" for the capture; step)


# --- records --------------------------------------------------------------------------------


@dataclass(frozen=True)
class StationResult:
    """One station calibrated: where its scan came from, what was accumulated, the alignment."""

    name: str
    scan: TlsScan
    accumulated: Accumulated
    alignment: Alignment
    seconds: float

    @property
    def accepted(self) -> bool:
        return self.alignment.accepted


@dataclass(frozen=True)
class CalibrationRun:
    """A capture calibrated (in memory). T_cam_lidar: the extrinsic in use (refined or not)."""

    capture: Capture
    stations: tuple[StationResult, ...]
    intrinsics: Intrinsics
    T_cam_lidar: np.ndarray
    refinement: Refinement | None
    config: CalibrateConfig

    @property
    def all_accepted(self) -> bool:
        return all(s.accepted for s in self.stations)


# --- the pipeline ---------------------------------------------------------------------------


def calibrate(
    capture_dir: str | os.PathLike,
    cfg: CalibrateConfig | None = None,
    *,
    stations: Sequence[str] | None = None,
    refine_extrinsic: bool | None = None,
    progress: CalibrationCallback | None = None,
) -> CalibrationRun:
    """Calibrate the stations of a capture (all, or `stations` by name). Writes nothing.
    refine_extrinsic: None takes `cfg.refine_extrinsic`; without an accepted station there is
    nothing to refine from and T_cam_lidar stays as given."""
    cfg = cfg or CalibrateConfig()
    if refine_extrinsic is None:
        refine_extrinsic = cfg.refine_extrinsic
    tell: CalibrationCallback = progress or (lambda station, step: None)
    cap = open_capture(capture_dir)
    size = (cap.intrinsics.width, cap.intrinsics.height)
    cap.frames().check_size(size, "rig.yaml's camera.intrinsics are for")
    names = _station_names(cap, stations)
    windows = _windows(cap, names, cfg.accumulate, tell)
    tell("*", "reading the LiDAR recording")
    with cap.open_lidar() as rec:
        data = collect(rec, windows, cfg.accumulate)
    results = tuple(_station(cap, name, data[name], cfg, tell) for name in names)
    T_cam_lidar, refinement = cap.T_cam_lidar, None
    if refine_extrinsic and any(r.accepted for r in results):
        tell("*", "refining T_cam_lidar")
        refinement = refine_T_cam_lidar(cap, results, cfg)
        T_cam_lidar = refinement.T_cam_lidar
    return CalibrationRun(cap, results, cap.intrinsics, T_cam_lidar, refinement, cfg)


def _station_names(cap: Capture, wanted: Sequence[str] | None) -> list[str]:
    if not cap.station_names:
        raise StationError(f"{cap.root}: rig.yaml lists no TLS station to calibrate")
    if not wanted:
        return cap.station_names
    unknown = [n for n in wanted if n not in cap.station_names]
    if unknown:
        raise StationError(f"{cap.root}: no station {unknown[0]!r}, have {cap.station_names}")
    return list(dict.fromkeys(wanted))


def _windows(
    cap: Capture, names: list[str], cfg: AccumulateConfig, tell: CalibrationCallback
) -> dict[str, tuple[int, int]]:
    windows = {n: _window(cap.station(n).window_ns) for n in names}
    if cfg.window == "detect":
        tell("*", "detecting still windows")
        with cap.open_lidar() as rec:
            still = detect_still_windows(rec, cfg)
        windows = {n: pick_window(w, still, n) for n, w in windows.items()}
    return windows


def _window(window_ns: Sequence[int]) -> tuple[int, int]:
    return int(window_ns[0]), int(window_ns[1])


def _station(
    cap: Capture, name: str, data: WindowData, cfg: CalibrateConfig, tell: CalibrationCallback
) -> StationResult:
    start = time.perf_counter()
    tell(name, "accumulating")
    acc = accumulate(data, cfg.accumulate)
    tell(name, "reading the scan")
    scan = read_tls(cap.scan_path(name))
    tell(name, "registering")
    alignment = align(acc.points, scan.points, cap.T_lidar_tls_init(name), cfg.registration)
    return StationResult(name, scan, acc, alignment, time.perf_counter() - start)


# --- station frames -------------------------------------------------------------------------


def station_frames(cap: Capture, window_ns: tuple[int, int], limit: int | None = None) -> list[int]:
    """Indices of the camera frames inside a window (LiDAR clock), middle first; the frame
    nearest the window's middle when none falls inside."""
    frames = cap.frames()
    t = np.asarray(frames.timestamps_ns, np.int64) - int(cap.rig.camera.time_offset_ns)
    mid = (window_ns[0] + window_ns[1]) // 2
    inside = np.flatnonzero((t >= window_ns[0]) & (t <= window_ns[1]))
    if len(inside) == 0:
        inside = np.array([int(np.argmin(np.abs(t - mid)))])
    order = inside[np.argsort(np.abs(t[inside] - mid), kind="stable")]
    return [int(i) for i in order[:limit]]


def refine_T_cam_lidar(
    cap: Capture, results: Sequence[StationResult], cfg: CalibrateConfig
) -> Refinement:
    """Refine cap's T_cam_lidar from the accepted stations' frames
    (`dataset.calibration.extrinsic`)."""
    frames = cap.frames()
    accepted = [s for s in results if s.accepted]
    refine_cfg = cfg.refine
    if refine_cfg.method == "mi" and any(st.scan.intensity is None for st in accepted):
        # a scan without reflectance (XYZ, some PLY/PCD files) has only its geometry to offer
        refine_cfg = refine_cfg.model_copy(update={"method": "edges"})
    prepared: list[MiFrame | EdgeFrame] = []
    for st in accepted:
        pts = transform_points(st.alignment.T_lidar_tls, st.scan.points)
        window = st.accumulated.window_ns
        images = [
            frames.load(i) for i in station_frames(cap, window, cfg.refine_frames_per_station)
        ]
        # one still camera: for the mutual information its frames are averaged into one
        groups: list[np.ndarray | list[np.ndarray]] = (
            [images] if refine_cfg.method == "mi" else list(images)
        )
        for image in groups:
            prepared.append(
                prepare(image, pts, cap.intrinsics, cap.T_cam_lidar, refine_cfg, st.scan.intensity)
            )
    if not prepared:
        raise StationError("--refine-extrinsic needs at least one accepted station")
    return refine(prepared, cap.intrinsics, cap.T_cam_lidar, refine_cfg)
