"""Convert recordings between pcap and LVX, write them as bags, or export their points
(`convert_recording`).

Conversion copies the Livox datagrams bit for bit and in order: pcap(ng) -> LVX v1.1 -> pcap
gives back the same payloads. Any recording, a bag included, can be written as a ROS 1 `.bag`,
a ROS 2 bag folder or a bare `.mcap` (`rig.ros.conversion`); a bag holds no datagrams, so it
cannot become a pcap or LVX file. LVX has no capture times; going to pcap, a packet's own stamp is
its capture time when it looks like Unix time (PTP or GPS stamps between 2000 and 2100), else the
input file's modification time plus the stamp's offset from the first such stamp.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rig.errors import FormatError
from rig.livox import DataType, LidarPoints, TimestampType, decode_datagrams
from rig.recording.batches import RecordingStats
from rig.recording.export import EXPORTERS
from rig.recording.lvx_format import DEFAULT_FRAME_DURATION_MS, LvxDevice
from rig.recording.lvx_reader import LvxReader
from rig.recording.lvx_writer import LvxWriter
from rig.recording.pcap_format import (
    LIVOX_DATA_PORT,
    LIVOX_IMU_SOURCE_PORT,
    LIVOX_POINT_SOURCE_PORT,
)
from rig.recording.pcap_reader import PcapReader
from rig.recording.pcap_writer import PcapWriter
from rig.recording.reader import Recording
from rig.recording.registry import open_recording
from rig.ros.conversion import BagOptions, write_bag
from rig.ros.reader import DEFAULT_IMU_TOPIC
from rig.ros.writer import bag_kind

_UNIX_2000_NS = 946_684_800 * 1_000_000_000
_UNIX_2100_NS = 4_102_444_800 * 1_000_000_000
_LIDAR_IP = 0xC0A80164  # 192.168.1.100 (+ device index) for LVX -> pcap
_HOST = ("192.168.1.50", LIVOX_DATA_PORT)

ConvertCallback = Callable[[int], None]  # (bytes or datagrams done)


@dataclass(frozen=True)
class DatagramRun:
    """Valid Livox datagrams of one stretch of a recording, in file order.

    buf, offsets, lengths: the datagrams (`buf[offsets[i]:][:lengths[i]]`); stamps_ns: packet
    stamps (`rig.livox.stamps_to_ns`); timestamp_type, data_type: (n,) uint8; device: (n,) LVX
    device index; capture_ns, src_ip, src_port: (n,) from a pcap, or None for LVX.
    """

    buf: np.ndarray
    offsets: np.ndarray
    lengths: np.ndarray
    stamps_ns: np.ndarray
    timestamp_type: np.ndarray
    data_type: np.ndarray
    device: np.ndarray
    capture_ns: np.ndarray | None = None
    src_ip: np.ndarray | None = None
    src_port: np.ndarray | None = None


@dataclass
class ConvertResult:
    """What `convert_recording` wrote: datagrams or points, and what it skipped."""

    output: Path
    kind: str  # "pcap", "lvx", "ply", "las", "csv", "rosbag1", "rosbag2", "mcap"
    datagrams: int = 0
    points: int = 0
    messages: dict[str, int] = field(default_factory=dict)  # per topic, for a bag
    skipped: dict[str, int] = field(default_factory=dict)
    bad: dict[str, int] = field(default_factory=dict)


def datagram_runs(rec: Recording, sources: list[int] | None = None) -> Iterator[DatagramRun]:
    """The recording's valid datagrams, chunk by chunk (bad ones raise or are counted in
    `rec.stats`, per the recording's strict flag). pcap devices: one per source IPv4 address,
    numbered in the order of `sources`, then of first appearance."""
    reader = rec.reader
    stats = rec.begin_pass()
    if isinstance(reader, LvxReader):
        yield from _lvx_runs(reader, stats)
    elif isinstance(reader, PcapReader):
        yield from _pcap_runs(reader, stats, sources)
    else:
        raise FormatError(
            f"a {rec.format} recording holds no Livox datagrams: write it as a bag (.bag, .mcap, "
            "a ROS 2 folder) or export its points (.ply, .las, .csv)"
        )
    rec.end_pass(stats)


def _lvx_runs(reader: LvxReader, stats: RecordingStats) -> Iterator[DatagramRun]:
    for block in reader.blocks():
        batch = reader.decode_block(block)
        stats.add_bad(batch.bad)
        keep = np.isin(block.offsets + block.base_offset, batch.packets["offset"])
        yield DatagramRun(
            block.buf,
            block.offsets[keep],
            block.lengths[keep],
            batch.packets["timestamp_ns"],
            batch.packets["timestamp_type"],
            batch.packets["data_type"],
            block.device_index[keep].astype(np.int64),
        )


def _pcap_runs(
    reader: PcapReader, stats: RecordingStats, sources: list[int] | None
) -> Iterator[DatagramRun]:
    devices = {ip: i for i, ip in enumerate(sources or [])}
    for chunk in reader.datagram_chunks():
        batch = decode_datagrams(
            chunk.buf,
            chunk.offsets,
            chunk.lengths,
            strict=reader.strict,
            base_offset=chunk.base_offset,
        )
        stats.add_bad(batch.bad)
        keep = np.isin(chunk.offsets + chunk.base_offset, batch.packets["offset"])
        ips = chunk.src_ip[keep]
        for ip in _in_first_order(ips):
            devices.setdefault(ip, len(devices))
        yield DatagramRun(
            chunk.buf,
            chunk.offsets[keep],
            chunk.lengths[keep],
            batch.packets["timestamp_ns"],
            batch.packets["timestamp_type"],
            batch.packets["data_type"],
            _lookup(devices, ips),
            chunk.capture_ns[keep],
            ips,
            chunk.src_port[keep],
        )


def _in_first_order(values: np.ndarray) -> list[int]:
    """The distinct values in the order of their first appearance."""
    _, first = np.unique(values, return_index=True)
    return values[np.sort(first)].tolist()


def _lookup(table: dict[int, int], keys: np.ndarray) -> np.ndarray:
    """table[k] for each key, vectorised."""
    if not len(keys):
        return np.zeros(0, np.int64)
    ks = np.array(list(table), np.int64)
    vs = np.array(list(table.values()), np.int64)
    order = np.argsort(ks)
    return vs[order][np.searchsorted(ks[order], keys.astype(np.int64))]


def _pcap_sources(reader: PcapReader) -> list[int]:
    """Source IPv4 addresses of the Livox datagrams, in order of first appearance (a cheap pass
    without decoding, so the LVX header can list the devices before the frames)."""
    seen: dict[int, None] = {}
    for chunk in reader.datagram_chunks():
        for ip in _in_first_order(chunk.src_ip):
            seen.setdefault(ip, None)
    return list(seen)


class _CaptureClock:
    """Capture times for datagrams that have none (LVX -> pcap)."""

    def __init__(self, base_ns: int) -> None:
        self.base_ns = base_ns
        self.first: int | None = None

    def __call__(self, stamps: np.ndarray, timestamp_type: np.ndarray) -> np.ndarray:
        unix = (
            ((timestamp_type == TimestampType.PTP) | (timestamp_type == TimestampType.GPS))
            & (stamps >= _UNIX_2000_NS)
            & (stamps < _UNIX_2100_NS)
        )
        out = stamps.copy()
        other = ~unix
        if other.any():
            if self.first is None:
                self.first = int(stamps[other][0])
            out[other] = np.maximum(self.base_ns + (stamps[other] - self.first), 0)
        return out


def convert_recording(
    source: str | os.PathLike,
    output: str | os.PathLike,
    *,
    port: int | None = None,
    strict: bool = True,
    progress: ConvertCallback | None = None,
    topic: str | None = None,
    imu_topic: str | None = DEFAULT_IMU_TOPIC,
    bag: BagOptions | None = None,
) -> ConvertResult:
    """Convert a pcap / pcapng / LVX recording or a bag by `output`'s suffix: .pcap (libpcap,
    ns), .lvx (v1.1), a bag (.bag ROS 1, .mcap, no suffix: a ROS 2 folder; laid out by `bag`),
    or a point export (.ply, .las, .csv). topic / imu_topic: a bag input's topics.
    progress(bytes_done) is called per chunk of an export (messages done for a bag input),
    progress(datagrams_done) per chunk of a conversion, progress(points_done) per bag frame."""
    output = Path(output)
    suffix = output.suffix.lower()
    targets = (".pcap", ".lvx", *EXPORTERS, ".bag", ".mcap")
    kind = bag_kind(output)
    if suffix not in targets and kind is None:
        raise FormatError(
            f"expected an output ending in {', '.join(targets)} or a ROS 2 bag folder name "
            f"without a suffix, got {output.name!r}"
        )
    if output.exists() and output.resolve() == Path(source).resolve():
        # The output replaces its target only at the end, but it would still replace the input.
        raise FormatError(f"the output {output} is the input file; give another name")
    tell = progress or _ignore
    with open_recording(source, port=port, strict=strict, topic=topic, imu_topic=imu_topic) as rec:
        result = ConvertResult(output, kind or suffix.lstrip("."))
        if kind is not None:
            written = write_bag(output, kind, rec.sweeps, bag or BagOptions(), tell)
            result.points, result.messages = written.points, written.counts
        elif suffix in EXPORTERS:
            result.points = EXPORTERS[suffix](output, _points(rec, tell))
        elif suffix == ".lvx":
            result.datagrams = _to_lvx(rec, output, tell)
        else:
            result.datagrams = _to_pcap(rec, output, int(Path(source).stat().st_mtime_ns), tell)
        result.skipped = dict(rec.stats.skipped)
        result.bad = dict(rec.stats.bad)
    return result


def _ignore(done: int) -> None:
    pass


def _points(rec: Recording, progress: ConvertCallback) -> Iterator[LidarPoints]:
    for batch in rec.chunks():
        if len(batch.packets):
            progress(int(batch.packets["offset"][-1]))
        yield batch.points


def _to_lvx(rec: Recording, output: Path, progress: ConvertCallback) -> int:
    reader = rec.reader
    sources = _pcap_sources(reader) if isinstance(reader, PcapReader) else None
    if sources is None:
        devices = list(rec.devices)
    elif len(sources) > 255:
        raise FormatError(
            f"an LVX file holds at most 255 devices, the capture has Livox data from "
            f"{len(sources)} source addresses"
        )
    else:
        devices = [LvxDevice(device_index=i) for i in range(max(1, len(sources)))]
    frame_ms = (
        reader.frame_duration_ms if isinstance(reader, LvxReader) else DEFAULT_FRAME_DURATION_MS
    )
    done = 0
    with LvxWriter(output, devices, frame_ms) as writer:
        for run in datagram_runs(rec, sources):
            if len(run.offsets):
                writer.write_datagrams(run.buf, run.offsets, run.lengths, run.device)
                done += len(run.offsets)
                progress(done)
    return done


def _to_pcap(rec: Recording, output: Path, file_time_ns: int, progress: ConvertCallback) -> int:
    clock = _CaptureClock(file_time_ns)
    done = 0
    with PcapWriter(output) as writer:
        for run in datagram_runs(rec):
            if not len(run.offsets):
                continue
            if run.capture_ns is not None and run.src_ip is not None and run.src_port is not None:
                capture, ips, ports = run.capture_ns, run.src_ip, run.src_port
            else:
                capture = clock(run.stamps_ns, run.timestamp_type)
                ips = (_LIDAR_IP + run.device).astype(np.uint32)
                ports = np.where(
                    run.data_type == DataType.IMU, LIVOX_IMU_SOURCE_PORT, LIVOX_POINT_SOURCE_PORT
                )
            writer.write_datagrams(
                run.buf, run.offsets, run.lengths, capture, dst=_HOST, src_ips=ips, src_ports=ports
            )
            done += len(run.offsets)
            progress(done)
    return done
