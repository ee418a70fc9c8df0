"""A recording's Livox stream, and optionally a capture's camera frames and NMEA log, written as
one bag the way livox_ros_driver records it (`write_bag`).

Points go out in frames of `frame_ms` (100 ms, the driver's 10 Hz default) cut on the points'
own times: one CustomMsg (default) or PointCloud2 per frame, logged at the frame's end (when the
driver would publish it), header stamp = the frame's first point time. Every point slot is
kept, no-return slots as (0, 0, 0), so a bag read back gives the recording's points, times, tags
and reflectivities. Each IMU sample is one sensor_msgs/Imu logged at its own time. Camera frames
(a frames folder) become sensor_msgs/Image messages stamped and logged at their camera-clock
times (rgb8, mono8/16, or bayer_xxxx8/16 for mosaics); NMEA lines become nmea_msgs/Sentence
messages stamped with the latest RMC time.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.errors import FormatError
from rig.livox import LidarPoints
from rig.ros.definitions import (
    CUSTOM_MSG_TYPES,
    IMAGE,
    IMU,
    NMEA_SENTENCE,
    POINTCLOUD2,
)
from rig.ros.messages import custom_msg, image_msg, imu_msg, pointcloud2_msg, sentence_msg
from rig.ros.writer import BagWriter

POINT_FORMATS = ("custommsg", "pointcloud2")


@dataclass(frozen=True)
class BagOptions:
    """How `write_bag` lays out a bag. points_as: "custommsg" or "pointcloud2"; frame_ms: the
    point frame length; storage: a ROS 2 folder's ("sqlite3" or "mcap"); frames / nmea: a
    camera frames folder and an NMEA log to add (bayer: the frames are mosaics of this pattern);
    the topics to write them on."""

    points_as: str = "custommsg"
    frame_ms: float = 100.0
    storage: str = "sqlite3"
    lidar_topic: str = "/livox/lidar"
    imu_topic: str = "/livox/imu"
    frames: Path | None = None
    bayer: str | None = None
    camera_topic: str = "/camera/image"
    nmea: Path | None = None
    gnss_topic: str = "/nmea_sentence"

    def __post_init__(self) -> None:
        if self.points_as not in POINT_FORMATS:
            raise FormatError(
                f"expected points as {' or '.join(POINT_FORMATS)}, got {self.points_as!r}"
            )
        if not 0 < self.frame_ms <= 4000:
            raise FormatError(f"expected a frame length of 0 to 4000 ms, got {self.frame_ms:g}")


@dataclass(frozen=True)
class WrittenBag:
    """What `write_bag` wrote: messages per topic and the point slots."""

    path: Path
    counts: dict[str, int]
    points: int


Sweeps = Callable[[int], Iterable]  # duration ns -> Recording.sweeps(duration)


def write_bag(
    path: str | os.PathLike,
    kind: str,
    sweeps: Sweeps,
    options: BagOptions,
    progress: Callable[[int], None] | None = None,
) -> WrittenBag:
    """Write the bag (see the module docstring). `sweeps(d)` gives the recording's windows of d
    ns (`rig.recording.Recording.sweeps`); progress(points written) is called per frame."""
    path = Path(path)
    frame_ns = round(options.frame_ms * 1e6)
    with BagWriter(path, kind, options.storage) as bag:
        ros1 = bag.ros1
        pc2 = options.points_as == "pointcloud2"
        points_type = POINTCLOUD2 if pc2 else CUSTOM_MSG_TYPES[0 if ros1 else 1]
        bag.add_topic(options.lidar_topic, points_type)
        bag.add_topic(options.imu_topic, IMU)
        n_points = 0
        for seq, sweep in enumerate(sweeps(frame_ns)):
            imu = sweep.imu.select(np.argsort(sweep.imu.timestamp_ns, kind="stable"))
            for t, g, a in zip(imu.timestamp_ns.tolist(), imu.gyro, imu.acc):
                bag.write(
                    options.imu_topic, t, imu_msg(t, g, a, ros1, bag.counts[options.imu_topic])
                )
            pts: LidarPoints = sweep.points
            if not len(pts):
                continue
            if not bool((np.diff(pts.timestamp_ns) >= 0).all()):
                pts = pts.select(np.argsort(pts.timestamp_ns, kind="stable"))
            value = pointcloud2_msg(pts, ros1, seq) if pc2 else custom_msg(pts, ros1, seq)
            log = max(int(sweep.end_ns), int(pts.timestamp_ns[-1]))
            bag.write(options.lidar_topic, log, value)
            n_points += len(pts)
            if progress is not None:
                progress(n_points)
        if options.frames is not None:
            _write_frames(bag, options)
        if options.nmea is not None:
            _write_nmea(bag, options)
        counts = dict(bag.counts)
    return WrittenBag(path, counts, n_points)


def _write_frames(bag: BagWriter, options: BagOptions) -> None:
    from rig.frames import FrameFolder, bayer_pattern

    assert options.frames is not None
    folder = FrameFolder(options.frames)  # as stored: mosaics stay mosaics
    pattern = None if options.bayer is None else bayer_pattern(options.bayer)
    bag.add_topic(options.camera_topic, IMAGE)
    for i, frame in enumerate(folder):
        img = frame.image()
        if pattern is not None and img.ndim != 2:
            raise FormatError(f"{frame.path}: --bayer {pattern} needs single-channel mosaics")
        t = int(frame.timestamp_ns)
        bag.write(options.camera_topic, t, image_msg(t, img, bag.ros1, pattern, i))


def _write_nmea(bag: BagWriter, options: BagOptions) -> None:
    from rig.errors import SyncError
    from rig.nmea import parse_rmc

    assert options.nmea is not None
    try:
        text = options.nmea.read_text(encoding="ascii", errors="replace")
    except OSError as err:
        raise FormatError(f"cannot read the NMEA log {options.nmea}: {err}") from err
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    times: list[int | None] = []
    last: int | None = None
    for line in lines:
        try:
            fix = parse_rmc(line[line.rfind("$") :] if "$" in line else line)
            last = fix.utc.to_ns() + round(fix.fraction_s * 1e9)
        except SyncError:
            pass
        times.append(last)
    first = next((t for t in times if t is not None), None)
    if first is None:
        raise FormatError(f"{options.nmea}: no RMC sentence gives the log a time")
    bag.add_topic(options.gnss_topic, NMEA_SENTENCE)
    log = first
    for i, (line, t) in enumerate(zip(lines, times)):
        stamp = first if t is None else t
        log = max(log, stamp)  # a log whose fixes step back keeps its order
        bag.write(options.gnss_topic, log, sentence_msg(stamp, line, bag.ros1, i))
