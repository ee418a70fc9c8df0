"""`open_recording`: a recorded Livox file (pcap, pcapng, LVX) or bag (ROS 1, ROS 2, MCAP)
opened with the reader its first bytes call for.

`READERS` is an explicit registry: format name -> how to recognise the format from the file's
first 16 bytes and how to open it. The suffix is not trusted; a folder is a ROS 2 bag when it
holds a metadata.yaml.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from rig.errors import FormatError
from rig.recording.lvx_format import SIGNATURE
from rig.recording.lvx_reader import LvxReader
from rig.recording.pcap_format import PCAP_MAGIC, PCAPNG_SECTION_HEADER
from rig.recording.pcap_reader import PcapReader
from rig.recording.reader import Recording, RecordingReader
from rig.ros.bagfile import MCAP_MAGIC, ROSBAG1_MAGIC, SQLITE_MAGIC, bag_format
from rig.ros.reader import DEFAULT_IMU_TOPIC, BagReader


@dataclass(frozen=True)
class ReadOptions:
    """What `open_recording` passes to a format's opener (see there)."""

    port: int | None = None
    strict: bool = True
    point_interval_ns: int | None = None
    topic: str | None = None
    imu_topic: str | None = DEFAULT_IMU_TOPIC
    imu_required: bool = False


Opener = Callable[[Path, ReadOptions], RecordingReader]


@dataclass(frozen=True)
class RecordingFormat:
    """One registry entry: how to recognise a format from the file's first 16 bytes, and open it."""

    name: str
    matches: Callable[[bytes], bool]
    open: Opener


def _open_pcap(path: Path, o: ReadOptions) -> PcapReader:
    return PcapReader(path, port=o.port, strict=o.strict, point_interval_ns=o.point_interval_ns)


def _open_lvx(path: Path, o: ReadOptions) -> LvxReader:
    return LvxReader(path, strict=o.strict, point_interval_ns=o.point_interval_ns)


def _open_bag(path: Path, o: ReadOptions) -> BagReader:
    return BagReader(path, topic=o.topic, imu_topic=o.imu_topic, imu_required=o.imu_required,
                     strict=o.strict)  # fmt: skip


def _is_pcap(head: bytes) -> bool:
    return head[:4] in PCAP_MAGIC


def _is_pcapng(head: bytes) -> bool:
    return head[:4] == PCAPNG_SECTION_HEADER.to_bytes(4, "little")


def _is_lvx(head: bytes) -> bool:
    return head[:10] == SIGNATURE


READERS: dict[str, RecordingFormat] = {
    "pcap": RecordingFormat("pcap", _is_pcap, _open_pcap),
    "pcapng": RecordingFormat("pcapng", _is_pcapng, _open_pcap),
    "lvx": RecordingFormat("lvx", _is_lvx, _open_lvx),
    "rosbag1": RecordingFormat("rosbag1", lambda h: h.startswith(ROSBAG1_MAGIC), _open_bag),
    "rosbag2": RecordingFormat("rosbag2", lambda h: h.startswith(SQLITE_MAGIC), _open_bag),
    "mcap": RecordingFormat("mcap", lambda h: h.startswith(MCAP_MAGIC), _open_bag),
}


def detect_format(path: str | os.PathLike) -> str:
    """The registry name of the file's format, from its magic bytes (the suffix is not trusted)."""
    path = Path(path)
    if path.is_dir():
        if bag_format(path) == "rosbag2":
            return "rosbag2"
        raise FormatError(
            f"expected a recording file or a ROS 2 bag folder, got the folder {path.name!r} "
            "without a metadata.yaml"
        )
    if path.name == "metadata.yaml":
        return "rosbag2"
    with open(path, "rb") as f:
        head = f.read(16)
    for name, fmt in READERS.items():
        if fmt.matches(head):
            return name
    raise FormatError(
        f"expected a pcap, pcapng or LVX file or a ROS 1 / ROS 2 / MCAP bag, got {path.name!r} "
        f"starting with {head[:10].hex(' ') or 'nothing (empty file)'}",
        0,
    )


def open_recording(
    path: str | os.PathLike,
    *,
    port: int | None = None,
    strict: bool = True,
    point_interval_ns: int | None = None,
    topic: str | None = None,
    imu_topic: str | None = DEFAULT_IMU_TOPIC,
    imu_required: bool = False,
) -> Recording:
    """Open a pcap, pcapng or LVX (v1.0, v1.1) recording of Livox SDK-1 packets, or the Livox
    topic of a ROS 1 / ROS 2 / MCAP bag (`rig.ros.BagReader`).

    port: pcap only, the UDP destination port of the Livox data (the SDK's data port is 56001);
    None keeps every UDP datagram that looks like a Livox packet (protocol version 5, a known
    data type), and counts the rest as skipped. With a port, every datagram to it must be valid.
    strict: raise FormatError / PacketError (with the byte offset) on the first malformed record
    or packet; otherwise skip and count them in `Recording.stats` and carry on.
    point_interval_ns: time between samples; None takes the data type's default.
    topic, imu_topic, imu_required: bags only, the point topic (default /livox/lidar) and the
    IMU topic (None: none; a missing one is no IMU unless imu_required).
    """
    path = Path(path)
    options = ReadOptions(port, strict, point_interval_ns, topic, imu_topic, imu_required)
    reader = READERS[detect_format(path)].open(path, options)
    return Recording(path, reader)
