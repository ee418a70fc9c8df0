"""The simulator's ground truth, `OUT/truth/`: never read by the tools, only by tests and
benchmarks to score them.

    truth/truth.yaml          this schema (`Truth`)
    truth/trajectory.csv      T_world_lidar at 100 Hz: timestamp_ns,x,y,z,qx,qy,qz,qw (LiDAR clock)
    truth/depth/<stem>.npy    (H, W) float32 z-depth in metres of every station frame, 0 = no hit
    truth/moving/<stem>.png   (H, W) uint8: 0 static or sky, k + 1 where moving object k is seen

`<stem>` is the camera frame's file stem (e.g. frame_000123).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from rig.capture import CaptureError, Matrix4, Name, RelPath
from rig.files import OutputFile
from rig.settings import dump_yaml, read_yaml, validate

TRUTH_DIR = "truth"
TRUTH_FILE = "truth.yaml"
TRAJECTORY_HEADER = "timestamp_ns,x,y,z,qx,qy,qz,qw"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


Window = Annotated[list[int], Field(min_length=2, max_length=2)]


class StationTruth(_Strict):
    name: Name
    T_lidar_tls: Matrix4  # exact: maps the scan's points into the LiDAR frame at the station
    T_world_tls: Matrix4
    T_world_lidar: Matrix4  # the LiDAR's pose while parked
    static_window_ns: Window  # the vehicle is exactly still in [start, end] (LiDAR clock)
    scan_window_ns: Window  # the scanner's first and last column
    tls_points: int
    frames: list[str]  # stems of the camera frames taken in the rig.yaml window


class FrameTruth(_Strict):
    stem: str
    station: Name
    timestamp_ns: int  # as in camera/timestamps.csv (camera clock)
    lidar_time_ns: int  # the same instant on the LiDAR clock
    depth: RelPath  # relative to truth/
    moving: RelPath
    moving_objects: list[str]  # names of the movers seen in the frame


class MoverTruth(_Strict):
    name: str
    origin: list[float] = Field(min_length=3, max_length=3)  # world, at t0_ns
    yaw: float
    speed_mps: float
    t0_ns: int


class Truth(_Strict):
    version: int = 1
    preset: str
    seed: int
    world: str  # how the world frame is laid out
    T_cam_lidar: Matrix4
    T_vehicle_lidar: Matrix4
    T_vehicle_cam: Matrix4
    camera_time_offset_ns: int
    time_sync: str  # ptp or gps
    trajectory: RelPath  # relative to truth/, T_world_lidar
    stations: list[StationTruth]
    frames: list[FrameTruth]
    movers: list[MoverTruth]

    def station(self, name: str) -> StationTruth:
        for s in self.stations:
            if s.name == name:
                return s
        raise CaptureError(f"truth has no station {name!r}")


def save_truth(truth: Truth, truth_dir: Path) -> Path:
    p = truth_dir / TRUTH_FILE
    text = dump_yaml(truth.model_dump(mode="python"))
    with OutputFile(p) as out:
        out.file.write(text.encode("utf-8"))
    return p


def load_truth(path: str | os.PathLike) -> Truth:
    """truth.yaml, given the file, the truth/ folder or the capture folder."""
    p = Path(path)
    if p.is_dir():
        p = p / TRUTH_FILE if (p / TRUTH_FILE).is_file() else p / TRUTH_DIR / TRUTH_FILE
    return validate(Truth, read_yaml(p, CaptureError), str(p), CaptureError)


def write_trajectory(path: Path, t_ns: np.ndarray, T_world_lidar: np.ndarray) -> None:
    """Stamped poses (N,) int64 ns, (N, 4, 4) as CSV rows (quaternion x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(T_world_lidar[:, :3, :3]).as_quat()
    t = T_world_lidar[:, :3, 3]
    rows = [
        f"{int(ts)},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},{r[0]:.9f},{r[1]:.9f},{r[2]:.9f},{r[3]:.9f}"
        for ts, p, r in zip(t_ns, t, q)
    ]
    with OutputFile(path) as out:
        out.file.write((TRAJECTORY_HEADER + "\n" + "\n".join(rows) + "\n").encode())


def read_trajectory(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,) int64 ns, T_world_lidar (N, 4, 4)) from trajectory.csv."""
    from scipy.spatial.transform import Rotation

    data = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.float64, ndmin=2)
    raw = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.int64, usecols=0, ndmin=1)
    T = np.tile(np.eye(4), (len(data), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(data[:, 4:8]).as_matrix()
    T[:, :3, 3] = data[:, 1:4]
    return raw, T


def read_depth(truth_dir: str | os.PathLike, stem: str) -> np.ndarray:
    """The true (H, W) float32 z-depth of a station frame (metres, 0 = no hit)."""
    return np.load(Path(truth_dir) / "depth" / f"{stem}.npy")
