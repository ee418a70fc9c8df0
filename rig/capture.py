"""A capture folder and its description, `rig.yaml`: what a user measured about the rig and where
each recording of the capture lies. `lead-calibrate` and `lead-build-dataset` read it; the
simulator writes it; docs/capture-layout.md documents it with an annotated example.

Layout (paths in rig.yaml are relative to the folder holding rig.yaml, or absolute):

    CAPTURE/
      rig.yaml                  this description
      lidar/tele15.pcap         the Tele-15 stream (pcap, pcapng, LVX or a bag), points + IMU
      lidar/tele15.lvx          optional: the same stream in another container
      camera/                   frames (PNG, or Bayer mosaics) + timestamps.csv (`rig.camera`)
      tls/<station>.las         one VZ-2000 scan per station, scanner frame (LAS 1.4; PLY beside)
      gnss/nmea.log             optional: NMEA sentences ($GPRMC), one per line

A bag (ROS 1 .bag, ROS 2 folder, .mcap) may stand for any of the stream, the frames and the GNSS
log, with the topic to read (`lidar.topic`, `camera.topic`, `gnss.topic`); one bag may hold all
three.
      truth/                    simulator only: ground truth, never read by the tools

The schema is strict: unknown keys, wrong types and missing fields are errors, reported with the
key's path. Transforms follow `rig.geometry` (`T_a_b` maps frame b into frame a); times are
integer nanoseconds on the LiDAR clock except the camera's stamps (camera clock, see
`CameraSpec.time_offset_ns`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from rig.camera import Intrinsics
from rig.errors import RigError
from rig.files import OutputFile
from rig.geometry import GeometryError, as_transform
from rig.settings import dump_yaml, parse_yaml, read_yaml, validate

if TYPE_CHECKING:
    from rig.frames import Frames
    from rig.nmea import SpeedTrack
    from rig.recording import Recording

RIG_FILE = "rig.yaml"
SCHEMA_VERSION = 1

# Where the simulator puts things and where a user is advised to (any relative path works).
LAYOUT: dict[str, str] = {
    "rig": RIG_FILE,
    "lidar_pcap": "lidar/tele15.pcap",
    "lidar_lvx": "lidar/tele15.lvx",
    "camera": "camera",
    "tls": "tls",
    "gnss": "gnss/nmea.log",
    "truth": "truth",
}

RIGID_TOLERANCE = 1e-4  # hand-typed matrices with a few decimals must still pass


class CaptureError(RigError):
    """A capture folder or rig.yaml that cannot be used: bad YAML, schema violations, missing
    files. The message names the file and the offending keys."""


def _rigid(value: list[list[float]]) -> list[list[float]]:
    try:
        as_transform(value, "transform", RIGID_TOLERANCE)
    except GeometryError as err:
        raise ValueError(str(err).replace("transform: ", "")) from None
    return value


Matrix4 = Annotated[
    list[Annotated[list[float], Field(min_length=4, max_length=4)]],
    Field(min_length=4, max_length=4),
    AfterValidator(_rigid),
]
RelPath = Annotated[str, Field(min_length=1)]
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$", max_length=64)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)


class IntrinsicsSpec(_Strict):
    """Pinhole + OpenCV distortion (k1, k2, p1, p2[, k3[, k4, k5, k6]]); pixels, centres at
    integer coordinates (see `rig.camera`)."""

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    dist: list[float] = Field(default_factory=list)

    @model_validator(mode="after")
    def _dist_length(self) -> IntrinsicsSpec:
        if len(self.dist) not in (0, 4, 5, 8):
            raise ValueError(f"dist must have 0, 4, 5 or 8 coefficients, got {len(self.dist)}")
        return self

    def to_intrinsics(self) -> Intrinsics:
        return Intrinsics.from_dict(self.model_dump())

    @staticmethod
    def from_intrinsics(k: Intrinsics) -> IntrinsicsSpec:
        return IntrinsicsSpec.model_validate(k.to_dict())


class LidarSpec(_Strict):
    model: str = "Livox Tele-15"
    recording: RelPath  # pcap, pcapng, LVX or a bag: the one the tools read
    alternates: list[RelPath] = Field(default_factory=list)  # the same stream, other containers
    # bags only: the Livox topic (CustomMsg or PointCloud2; default /livox/lidar) and the
    # sensor_msgs/Imu topic (default /livox/imu where the bag has one; a named one must be there)
    topic: str | None = None
    imu_topic: str | None = None


class CameraSpec(_Strict):
    model: str = ""
    frames: RelPath  # folder with images and timestamps.csv, or a bag with `topic`
    topic: str | None = None  # a bag's sensor_msgs/Image or CompressedImage topic
    intrinsics: IntrinsicsSpec
    # camera stamp minus LiDAR stamp of the same instant: t_lidar = t_camera - time_offset_ns
    time_offset_ns: int = 0
    bayer: Literal["RG", "BG", "GR", "GB"] | None = None  # frames are Bayer mosaics of this pattern


class GnssSpec(_Strict):
    nmea: RelPath  # an NMEA log, or a bag with `topic`
    topic: str | None = None  # a bag's nmea_msgs/Sentence or sensor_msgs/NavSatFix topic


class StationSpec(_Strict):
    """A TLS station: the vehicle stood still for window_ns while the scanner stood nearby."""

    name: Name  # the scan's file stem; the same name in truth.yaml and calibration.yaml
    scan: RelPath  # LAS/LAZ (or PLY) in the scanner's own frame
    window_ns: list[int] = Field(min_length=2, max_length=2)  # [start, end], LiDAR clock
    T_lidar_tls_init: Matrix4  # rough guess: maps scan points into the LiDAR frame

    @model_validator(mode="after")
    def _window_order(self) -> StationSpec:
        if self.window_ns[1] <= self.window_ns[0]:
            raise ValueError(
                f"window_ns must be [start, end] with start < end, got {self.window_ns}"
            )
        return self


class RigSpec(_Strict):
    """The whole rig.yaml."""

    version: Literal[1]
    name: str = ""
    lidar: LidarSpec
    camera: CameraSpec
    T_cam_lidar: Matrix4  # maps LiDAR points into the camera frame
    gnss: GnssSpec | None = None
    stations: list[StationSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _unique_names(self) -> RigSpec:
        names = [s.name for s in self.stations]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"station names must be unique, repeated: {dup}")
        return self


def parse_rig(text: str, source: str = RIG_FILE) -> RigSpec:
    """Validate rig.yaml text; CaptureError naming `source` and each bad key otherwise."""
    data = parse_yaml(text, source, CaptureError)
    if not isinstance(data, dict):
        raise CaptureError(f"{source}: expected a mapping at the top, got {type(data).__name__}")
    return validate(RigSpec, data, source, CaptureError)


def rig_path(path: str | os.PathLike) -> Path:
    """rig.yaml itself, given either the file or the capture folder."""
    p = Path(path)
    return p / RIG_FILE if p.is_dir() else p


def load_rig(path: str | os.PathLike) -> RigSpec:
    """Read and validate rig.yaml (path: the file or its capture folder)."""
    p = rig_path(path)
    if not p.exists():
        raise CaptureError(f"{p}: no such file (a capture folder needs a {RIG_FILE})")
    data = read_yaml(p, CaptureError)
    if not isinstance(data, dict):
        raise CaptureError(f"{p}: expected a mapping at the top, got {type(data).__name__}")
    return validate(RigSpec, data, str(p), CaptureError)


_HEADER = """\
# Capture description (schema version 1): see docs/capture-layout.md.
# Paths are relative to this file's folder. Transforms T_a_b map frame b into frame a.
# Times are integer ns on the LiDAR clock; camera stamps are on the camera clock
# (t_lidar = t_camera - camera.time_offset_ns).
"""


def dump_rig(spec: RigSpec) -> str:
    """rig.yaml text of a spec (a comment header, then the keys in schema order; the bag topics
    only where set)."""
    data = spec.model_dump(mode="python")
    for section in ("lidar", "camera", "gnss"):
        for key in ("topic", "imu_topic"):
            if isinstance(data.get(section), dict) and data[section].get(key, 0) is None:
                del data[section][key]
    return _HEADER + dump_yaml(data)


def save_rig(spec: RigSpec, path: str | os.PathLike) -> Path:
    """Write rig.yaml atomically (path: the file or its folder). Returns the file's path."""
    p = rig_path(path)
    text = dump_rig(spec)
    parse_rig(text, str(p))  # never write a file the loader would refuse
    with OutputFile(p) as out:
        out.file.write(text.encode("utf-8"))
    return p


@dataclass(frozen=True)
class Capture:
    """An opened capture folder: `root` and its validated `rig`, with paths resolved."""

    root: Path
    rig: RigSpec

    def path(self, rel: str) -> Path:
        """A path from rig.yaml, resolved against the capture folder (absolute paths stay)."""
        p = Path(rel).expanduser()
        return p if p.is_absolute() else self.root / p

    @property
    def lidar_recording(self) -> Path:
        return self.path(self.rig.lidar.recording)

    @property
    def camera_frames(self) -> Path:
        return self.path(self.rig.camera.frames)

    def open_lidar(self, strict: bool = True) -> Recording:
        """The Tele-15 stream (`rig.recording.open_recording`), a bag's topics as rig.yaml says."""
        from rig.recording import open_recording
        from rig.ros.bagfile import is_bag
        from rig.ros.reader import DEFAULT_IMU_TOPIC

        lidar, path = self.rig.lidar, self.lidar_recording
        if not is_bag(path):
            for key in ("topic", "imu_topic"):
                if getattr(lidar, key) is not None:
                    raise CaptureError(
                        f"{self.root / RIG_FILE}: lidar.{key} applies to a bag, lidar.recording "
                        f"{lidar.recording} is not one"
                    )
            return open_recording(path, strict=strict)
        imu = lidar.imu_topic or DEFAULT_IMU_TOPIC
        return open_recording(path, strict=strict, topic=lidar.topic, imu_topic=imu,
                              imu_required=lidar.imu_topic is not None)  # fmt: skip

    def frames(self) -> Frames:
        """The camera frames: a frames folder, or a bag's image topic (`rig.ros.frames`)."""
        from rig.frames import FrameFolder
        from rig.ros.bagfile import is_bag

        cam, path = self.rig.camera, self.camera_frames
        if is_bag(path):
            if cam.topic is None:
                raise CaptureError(
                    f"{self.root / RIG_FILE}: camera.frames {cam.frames} is a bag: give "
                    "camera.topic, its image topic"
                )
            from rig.ros.frames import BagFrames

            return BagFrames(path, cam.topic, cam.bayer)
        if cam.topic is not None:
            raise CaptureError(
                f"{self.root / RIG_FILE}: camera.topic applies to a bag, camera.frames "
                f"{cam.frames} is not one"
            )
        return FrameFolder(path, bayer=cam.bayer)

    def speed_track(self) -> SpeedTrack:
        """The GNSS speed track (`rig.nmea`): an NMEA log, or a bag's GNSS topic. CaptureError
        without a gnss section."""
        from rig.nmea import read_speed_track
        from rig.ros.bagfile import is_bag

        gnss = self.rig.gnss
        if gnss is None:
            raise CaptureError(f"{self.root / RIG_FILE}: no gnss section")
        path = self.path(gnss.nmea)
        if not is_bag(path):
            if gnss.topic is not None:
                raise CaptureError(
                    f"{self.root / RIG_FILE}: gnss.topic applies to a bag, gnss.nmea "
                    f"{gnss.nmea} is not one"
                )
            return read_speed_track(path)
        if gnss.topic is None:
            raise CaptureError(
                f"{self.root / RIG_FILE}: gnss.nmea {gnss.nmea} is a bag: give gnss.topic"
            )
        from rig.ros.gnss import bag_speed_track

        return bag_speed_track(path, gnss.topic)

    @property
    def intrinsics(self) -> Intrinsics:
        return self.rig.camera.intrinsics.to_intrinsics()

    @property
    def T_cam_lidar(self) -> np.ndarray:
        return np.array(self.rig.T_cam_lidar, np.float64)

    @property
    def station_names(self) -> list[str]:
        return [s.name for s in self.rig.stations]

    def station(self, name: str) -> StationSpec:
        for s in self.rig.stations:
            if s.name == name:
                return s
        raise CaptureError(f"{self.root}: no station {name!r}, have {self.station_names}")

    def scan_path(self, name: str) -> Path:
        return self.path(self.station(name).scan)

    def T_lidar_tls_init(self, name: str) -> np.ndarray:
        return np.array(self.station(name).T_lidar_tls_init, np.float64)

    def missing_files(self) -> list[str]:
        """The rig.yaml entries whose file or folder does not exist, as 'key: path'."""
        from rig.ros.bagfile import is_bag

        want = [("lidar.recording", self.rig.lidar.recording, False)]
        want += [
            (f"lidar.alternates[{i}]", p, False) for i, p in enumerate(self.rig.lidar.alternates)
        ]
        want.append(("camera.frames", self.rig.camera.frames, True))
        if self.rig.gnss is not None:
            want.append(("gnss.nmea", self.rig.gnss.nmea, False))
        want += [(f"stations[{s.name}].scan", s.scan, False) for s in self.rig.stations]
        bad = []
        for key, rel, folder in want:
            p = self.path(rel)
            # frames: a folder or a bag; a bag may be a file or a ROS 2 folder
            if not (p.exists() if folder else p.is_file() or (p.is_dir() and is_bag(p))):
                bad.append(f"{key}: {rel}")
        return bad


def open_capture(folder: str | os.PathLike, *, check_files: bool = True) -> Capture:
    """Load a capture folder's rig.yaml; with `check_files`, every file it names must exist."""
    p = rig_path(folder)
    cap = Capture(p.parent, load_rig(p))
    if check_files:
        missing = cap.missing_files()
        if missing:
            raise CaptureError(f"{p}: {len(missing)} missing file(s): " + "; ".join(missing))
    return cap
