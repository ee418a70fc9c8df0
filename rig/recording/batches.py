"""Decoded packets as a pass over a recording yields them, and the one rule that cuts them into frames.

`PacketFrame` is a group of consecutive packets (an LVX frame, or a window of packet stamps in a
pcap); `RecordingStats` counts what a pass skipped; `slice_batch` / `concat_batches` split and
join `PacketBatch`es; `frame_starts` cuts a packet stream into frames, for the LVX writer and for
`Recording.frames` over a pcap alike.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rig.livox import DATA_TYPES, PACKET_RECORD, DataType, ImuSamples, LidarPoints, PacketBatch

DEFAULT_FRAME_NS = 50_000_000  # LVX frame length, and the window `Recording.frames` uses for pcap


@dataclass(frozen=True)
class PacketFrame:
    """A group of consecutive packets: an LVX frame, or a 50 ms window of packet stamps (pcap).

    device_index: (P,) uint8, the LVX device of each packet of `batch.packets` (0 for pcap).
    offset: byte offset of the frame header (LVX) or of its first datagram (pcap).
    """

    index: int
    offset: int
    batch: PacketBatch
    device_index: np.ndarray


@dataclass
class RecordingStats:
    """What a pass over a recording skipped.

    skipped: traffic that is not Livox data (pcap only), by kind ("non_ip", "non_udp",
    "fragment", "port", "non_livox", "link_type", "ipv6_ext").
    bad: malformed data counted in lenient mode, by reason (container: "truncated_tail",
    "record", "block", "snaplen", "malformed", "frame", "package", "device_index", ...; packets:
    the `PacketBatch.bad` reasons "truncated", "version", "data_type", "length", "timestamp").
    late_points / late_imu: samples `Recording.sweeps` dropped because their window was already
    complete (more than one window out of time order).
    """

    skipped: dict[str, int] = field(default_factory=dict)
    bad: dict[str, int] = field(default_factory=dict)
    late_points: int = 0
    late_imu: int = 0

    def add_bad(self, counts: dict[str, int]) -> None:
        add_counts(self.bad, counts)

    def add_skipped(self, counts: dict[str, int]) -> None:
        add_counts(self.skipped, counts)

    @property
    def bad_count(self) -> int:
        return sum(self.bad.values())


def add_counts(into: dict[str, int], counts: dict[str, int]) -> None:
    """Add `counts` into `into`, key by key, leaving out zeros."""
    for key, n in counts.items():
        if n:
            into[key] = into.get(key, 0) + int(n)


def _points_per_packet_table() -> np.ndarray:
    table = np.zeros(256, np.int64)
    for dt, info in DATA_TYPES.items():
        if dt != DataType.IMU:
            table[dt] = info.points_per_packet
    return table


POINTS_PER_PACKET = _points_per_packet_table()  # 0 for IMU and unknown types


def slice_batch(batch: PacketBatch, lo: int, hi: int) -> PacketBatch:
    """Packets lo:hi of a decoded SDK-1 batch with their points and IMU samples (both are in
    packet order). Not for LVX v1.0 batches, whose packages hold 100 points whatever their type."""
    dt = batch.packets["data_type"]
    per_packet = POINTS_PER_PACKET[dt]
    p0, p1 = int(per_packet[:lo].sum()), int(per_packet[:hi].sum())
    is_imu = dt == DataType.IMU
    i0, i1 = int(is_imu[:lo].sum()), int(is_imu[:hi].sum())
    return PacketBatch(
        batch.points.select(slice(p0, p1)),
        batch.imu.select(slice(i0, i1)),
        batch.packets[lo:hi],
        {},
    )


def concat_batches(batches: list[PacketBatch]) -> PacketBatch:
    """One batch of the given ones in order, their bad counts added up."""
    bad: dict[str, int] = {}
    for b in batches:
        add_counts(bad, b.bad)
    if len(batches) == 1:
        return PacketBatch(batches[0].points, batches[0].imu, batches[0].packets, bad)
    packets = (
        np.concatenate([b.packets for b in batches]) if batches else np.zeros(0, PACKET_RECORD)
    )
    return PacketBatch(
        LidarPoints.concat([b.points for b in batches]),
        ImuSamples.concat([b.imu for b in batches]),
        packets,
        bad,
    )


@dataclass
class FrameCut:
    """The frame `frame_starts` left open: its start stamp (None before the first packet) and
    how many packets it holds so far."""

    start_ns: int | None = None
    packets: int = 0


def frame_starts(
    stamps_ns: np.ndarray, duration_ns: int, state: FrameCut | None = None, max_packets: int = 8192
) -> np.ndarray:
    """Indices where a new frame starts when packets with these stamps are cut into frames.

    A frame covers [start, start + duration) of packet stamps on a grid from the first stamp.
    A packet stamped up to one duration before the frame start stays in it (IMU and point stamps
    interleave slightly out of order); a larger jump back (a clock reset, PPS wrap-around) starts
    a new grid. A frame never holds more than `max_packets` packets, whatever the stamps say.
    `state` carries the open frame across calls; the returned indices include 0 when the first
    packet opens a new frame.
    """
    stamps = np.asarray(stamps_ns, np.int64)
    if state is None:
        state = FrameCut()
    starts: list[int] = []
    i, n = 0, len(stamps)
    while i < n:
        start, count = state.start_ns, state.packets
        if start is None:
            state.start_ns, state.packets = int(stamps[i]), 0
            starts.append(i)
            continue
        lo, hi = start - duration_ns, start + duration_ns
        # Scan a growing window so that a long frame costs O(its length), not O(n) per frame.
        width = 256
        while True:
            j = min(n, i + width, i + max_packets - count)
            seg = stamps[i:j]
            out = np.flatnonzero((seg < lo) | (seg >= hi))
            if len(out) or j == n or j == i + max_packets - count:
                break
            width *= 4
        if len(out):
            k = i + int(out[0])
            t = int(stamps[k])
            if t >= hi:
                state.start_ns = start + ((t - start) // duration_ns) * duration_ns
            else:
                state.start_ns = t
            state.packets = 0
            starts.append(k)
            i = k
        else:
            state.packets = count + (j - i)
            i = j
            if state.packets >= max_packets and i < n:
                state.packets = 0
                starts.append(i)
    return np.asarray(sorted(set(starts)), np.int64)
