"""MEMS sweep accumulation per station: the Tele-15's non-repetitive pattern fills its field of
view in over time, so a station's static window, accumulated, is a dense cloud to register.

Where the vehicle moves during the window, the sweeps are deskewed and chained with poses from
KISS-ICP (point-to-point odometry) and accumulated in the LiDAR frame of the window's first
sweep. Stillness (for `detect_still_windows` and the `auto` motion check) is judged from the
IMU (gyro rate, specific-force spread) and from the odometry's displacement.

    windows = collect(recording, {"ScanPos001": (t0, t1), ...}, cfg)   # one pass
    acc = accumulate(windows["ScanPos001"], cfg)                         # -> Accumulated
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataset.calibration.config import AccumulateConfig, AccumulationMethod
from dataset.errors import StationError
from rig.geometry import interpolate_pose, invert, transform_points
from rig.livox import ImuSamples, LidarPoints


@dataclass(frozen=True)
class WindowData:
    """The raw samples of one window. points: valid returns only (lidar frame, metres)."""

    name: str
    window_ns: tuple[int, int]
    points: LidarPoints
    imu: ImuSamples


@dataclass(frozen=True)
class Accumulated:
    """A station's accumulated MEMS cloud.

    points: (N, 3) float64, metres, LiDAR frame at the window's start (the only frame when the
        vehicle stood still). reflectivity: (N,) uint8. timestamps_ns: (N,) int64.
    method: "static" or "odometry"; moved_m: how far the LiDAR moved in the window (odometry,
        0 when static); n_sweeps: odometry frames (or sweeps) gathered.
    """

    name: str
    window_ns: tuple[int, int]
    points: np.ndarray
    reflectivity: np.ndarray
    timestamps_ns: np.ndarray
    method: AccumulationMethod
    moved_m: float
    n_sweeps: int


# --- gathering ------------------------------------------------------------------------------


def usable(points: LidarPoints, cfg: AccumulateConfig) -> np.ndarray:
    """(N,) bool: real returns in range, not flagged as noise."""
    r = np.linalg.norm(points.xyz, axis=1)
    keep = points.valid & (r >= max(cfg.min_range_m, 1e-6)) & (r <= cfg.max_range_m)
    if cfg.drop_noise_tagged:
        keep &= (points.noise_intensity == 0) & (points.noise_spatial == 0)
    return keep


def collect(
    recording, windows: dict[str, tuple[int, int]], cfg: AccumulateConfig
) -> dict[str, WindowData]:
    """The points and IMU samples of every window, in one pass over `recording`
    (`rig.recording.Recording`). A window with no point raises StationError."""
    parts: dict[str, tuple[list, list]] = {name: ([], []) for name in windows}
    for sweep in recording.sweeps(cfg.sweep_ns):
        for name, (start, end) in windows.items():
            if sweep.end_ns <= start or sweep.start_ns >= end:
                continue
            p, imu = sweep.points, sweep.imu
            inside = (p.timestamp_ns >= start) & (p.timestamp_ns < end) & usable(p, cfg)
            parts[name][0].append(p.select(inside))
            keep = (imu.timestamp_ns >= start) & (imu.timestamp_ns < end)
            parts[name][1].append(ImuSamples(imu.timestamp_ns[keep], imu.gyro[keep], imu.acc[keep]))
    out = {}
    for name, (points, imu) in parts.items():
        merged = LidarPoints.concat(points)
        if len(merged) == 0:
            start, end = windows[name]
            raise StationError(
                f"station {name}: the recording holds no LiDAR return in its window "
                f"[{start}, {end}] ns"
            )
        out[name] = WindowData(name, windows[name], merged, ImuSamples.concat(imu))
    return out


def frames(points: LidarPoints, sweep_ns: int) -> list[LidarPoints]:
    """The points cut into consecutive `sweep_ns` frames (time-sorted, empty ones dropped)."""
    order = np.argsort(points.timestamp_ns, kind="stable")
    p = points.select(order)
    t0 = int(p.timestamp_ns[0])
    index = (p.timestamp_ns - t0) // sweep_ns
    cuts = np.flatnonzero(np.diff(index)) + 1
    return [p.select(slice(a, b)) for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(p)])]


# --- odometry -------------------------------------------------------------------------------


def odometry(parts: list[LidarPoints], cfg: AccumulateConfig) -> np.ndarray:
    """KISS-ICP over consecutive frames: (F, 4, 4) poses `T_world_lidar` at each frame's last
    stamp, the world being the LiDAR frame at the end of the first frame."""
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    kcfg = load_config(None)  # KISSConfig() alone leaves voxel_size unset and crashes
    kcfg.data.max_range = cfg.odometry_max_range_m
    kcfg.data.min_range = cfg.min_range_m
    kcfg.data.deskew = True
    kcfg.mapping.voxel_size = cfg.odometry_voxel_m
    odom = KissICP(kcfg)
    poses = []
    for part in parts:
        # KISS-ICP normalises stamps to [0, 1] per frame and poses the frame at its end
        odom.register_frame(part.xyz.astype(np.float64), _fraction(part.timestamp_ns))
        poses.append(np.array(odom.last_pose, dtype=np.float64))
    return np.stack(poses)


def _fraction(t_ns: np.ndarray) -> np.ndarray:
    t = t_ns.astype(np.float64)
    return (t - t.min()) / max(float(t.max() - t.min()), 1.0)


def deskew(parts: list[LidarPoints], poses: np.ndarray) -> list[np.ndarray]:
    """Every point moved into the world with the pose at its own time: interpolated between
    the previous frame's end and its frame's end (the first frame extrapolates the second's
    motion backwards). Returns (n, 3) float64 world points per frame."""
    out = []
    for i, part in enumerate(parts):
        start = poses[i - 1] if i > 0 else _pose_at_start(poses)
        T = interpolate_pose(start, poses[i], _fraction(part.timestamp_ns))
        xyz = part.xyz.astype(np.float64)
        out.append(np.einsum("kij,kj->ki", T[:, :3, :3], xyz) + T[:, :3, 3])
    return out


# --- stillness ------------------------------------------------------------------------------


def imu_still(imu: ImuSamples, cfg: AccumulateConfig, span_ns: int | None = None) -> np.ndarray:
    """(M,) bool per IMU sample: gyro rate and the spread of |specific force| over the
    surrounding `span_ns` (default cfg.still_span_ns) below the thresholds."""
    if len(imu) == 0:
        return np.zeros(0, dtype=bool)
    span = span_ns or cfg.still_span_ns
    t = imu.timestamp_ns
    lo = np.searchsorted(t, t - span // 2)
    hi = np.searchsorted(t, t + span // 2, side="right")
    g = np.linalg.norm(imu.gyro.astype(np.float64), axis=1)
    a = np.linalg.norm(imu.acc.astype(np.float64), axis=1)
    cg, ca, ca2 = (np.concatenate([[0.0], np.cumsum(x)]) for x in (g, a, a * a))
    n = hi - lo
    mean_g = (cg[hi] - cg[lo]) / n
    mean_a = (ca[hi] - ca[lo]) / n
    spread = np.sqrt(np.maximum((ca2[hi] - ca2[lo]) / n - mean_a**2, 0.0))
    return (mean_g < cfg.still_gyro_rad_s) & (spread < cfg.still_acc_spread_g)


def is_still(data: WindowData, cfg: AccumulateConfig) -> bool:
    """Whether the vehicle stood still over the whole window (by the IMU, when it has data)."""
    still = imu_still(data.imu, cfg, span_ns=min(cfg.still_span_ns, _span(data.window_ns)))
    return bool(len(still) == 0 or still.all())


def _span(window: tuple[int, int]) -> int:
    return max(int(window[1] - window[0]), 1)


def still_intervals(times_ns: np.ndarray, still: np.ndarray, min_ns: int) -> list[tuple[int, int]]:
    """Maximal runs of True in `still` (per sample at `times_ns`) lasting at least `min_ns`."""
    if len(still) == 0:
        return []
    edges = np.flatnonzero(np.diff(np.r_[0, still.astype(np.int8), 0]))
    runs = zip(edges[::2], edges[1::2] - 1)
    return [
        (int(times_ns[a]), int(times_ns[b])) for a, b in runs if times_ns[b] - times_ns[a] >= min_ns
    ]


def detect_still_windows(recording, cfg: AccumulateConfig) -> list[tuple[int, int]]:
    """Intervals (ns) in which the vehicle stood still: the IMU quiet and the odometry (over
    `still_span_ns`) slower than `still_speed_mps`. One pass over the recording."""
    points, imu = [], []
    for sweep in recording.sweeps(cfg.sweep_ns):
        points.append(sweep.points.select(usable(sweep.points, cfg)))
        imu.append(sweep.imu)
    imu_all = ImuSamples.concat(imu)
    parts = [p for p in points if len(p) >= 50]
    if len(imu_all) == 0 or not parts:
        return []
    poses = odometry(parts, cfg)
    ends = np.array([int(p.timestamp_ns.max()) for p in parts])
    speed = _speed(ends, poses[:, :3, 3], cfg.still_span_ns)
    quiet = imu_still(imu_all, cfg)
    # an IMU sample is still when the odometry frame around it is slow too
    frame = np.clip(np.searchsorted(ends, imu_all.timestamp_ns), 0, len(ends) - 1)
    still = quiet & (speed[frame] < cfg.still_speed_mps)
    return still_intervals(imu_all.timestamp_ns, still, cfg.min_still_ns)


def _speed(times_ns: np.ndarray, positions: np.ndarray, span_ns: int) -> np.ndarray:
    """Speed (m/s) per sample: displacement over the surrounding `span_ns` (ends clipped)."""
    lo = np.searchsorted(times_ns, times_ns - span_ns // 2)
    hi = np.clip(np.searchsorted(times_ns, times_ns + span_ns // 2, side="right") - 1, 0, None)
    dt = np.maximum((times_ns[hi] - times_ns[lo]) * 1e-9, 1e-3)
    return np.linalg.norm(positions[hi] - positions[lo], axis=1) / dt


def pick_window(
    rig_window: tuple[int, int], still: list[tuple[int, int]], name: str
) -> tuple[int, int]:
    """The still interval overlapping rig.yaml's window the most (StationError when none)."""
    a, b = rig_window
    overlaps = [(min(b, e) - max(a, s), (s, e)) for s, e in still]
    overlap, window = max(overlaps, default=(0, (a, b)))
    if overlap <= 0:
        raise StationError(
            f"station {name}: no still interval (IMU + odometry) overlaps its window [{a}, {b}] ns"
        )
    return window


# --- accumulation ---------------------------------------------------------------------------


def accumulate(data: WindowData, cfg: AccumulateConfig) -> Accumulated:
    """The window's points in one frame: as they are when the vehicle stood still, deskewed
    and chained with KISS-ICP poses when it moved (cfg.motion decides; "auto" asks the IMU)."""
    moving = cfg.motion == "odometry" or (cfg.motion == "auto" and not is_still(data, cfg))
    p = data.points
    if not moving:
        return Accumulated(data.name, data.window_ns, p.xyz.astype(np.float64), p.reflectivity,
                           p.timestamp_ns, "static", 0.0, len(frames(p, cfg.sweep_ns)))  # fmt: skip
    parts = frames(p, cfg.sweep_ns)
    poses = odometry(parts, cfg)
    world = np.concatenate(deskew(parts, poses))
    stamps = np.concatenate([part.timestamp_ns for part in parts])
    refl = np.concatenate([part.reflectivity for part in parts])
    # the reference: the LiDAR pose at the window's first stamp (the deskew's first pose)
    T_world_start = _pose_at_start(poses)
    points = transform_points(invert(T_world_start), world)
    moved = float(np.linalg.norm(poses[-1, :3, 3] - T_world_start[:3, 3]))
    return Accumulated(data.name, data.window_ns, points, refl, stamps, "odometry", moved,
                       len(parts))  # fmt: skip


def _pose_at_start(poses: np.ndarray) -> np.ndarray:
    """The pose at the first frame's start: its end pose moved back by one frame's motion."""
    if len(poses) < 2:
        return poses[0]
    return poses[0] @ invert(poses[1]) @ poses[0]
