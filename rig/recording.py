"""Recorded Livox files (pcap, pcapng, LVX) behind one entry point, `open_recording`.

The reader is chosen from the file's first bytes through `READERS`, an explicit registry (format
name -> how to recognise it and how to open it); the readers' modules are imported only when
their format is opened, so reading an LVX file never imports dpkt.

A `Recording` iterates its packets as `PacketBatch` chunks in file order, as frames (LVX frames;
50 ms windows of packet stamps for pcap), or as fixed time windows of point timestamps (`sweeps`).
`summarize` aggregates a whole recording chunk by chunk (memory bounded) for `lead-inspect`.

Times are integer nanoseconds on the sensor's clock (see `rig.livox.stamps_to_ns`).
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rig.errors import FormatError
from rig.livox import (
    DATA_TYPES,
    PACKET_RECORD,
    ImuSamples,
    LidarPoints,
    LidarStatus,
    PacketBatch,
)

DEFAULT_FRAME_NS = 50_000_000  # LVX frame length, and the window `Recording.frames` uses for pcap


# --- records -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Sweep:
    """Everything timestamped in [start_ns, end_ns): points (their sample times) and IMU samples."""

    start_ns: int
    end_ns: int
    points: LidarPoints
    imu: ImuSamples


@dataclass(frozen=True)
class Frame:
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
        _add_counts(self.bad, counts)

    def add_skipped(self, counts: dict[str, int]) -> None:
        _add_counts(self.skipped, counts)

    @property
    def bad_count(self) -> int:
        return sum(self.bad.values())


def _add_counts(into: dict[str, int], counts: dict[str, int]) -> None:
    for key, n in counts.items():
        if n:
            into[key] = into.get(key, 0) + int(n)


# --- batches -------------------------------------------------------------------------------------


def _points_per_packet_table() -> np.ndarray:
    table = np.zeros(256, np.int64)
    for dt, info in DATA_TYPES.items():
        if dt != 6:
            table[dt] = info.points_per_packet
    return table


POINTS_PER_PACKET = _points_per_packet_table()  # 0 for IMU and unknown types


def slice_batch(batch: PacketBatch, lo: int, hi: int) -> PacketBatch:
    """Packets lo:hi of a decoded SDK-1 batch with their points and IMU samples (both are in
    packet order). Not for LVX v1.0 batches, whose packages hold 100 points whatever their type."""
    dt = batch.packets["data_type"]
    per_packet = POINTS_PER_PACKET[dt]
    p0, p1 = int(per_packet[:lo].sum()), int(per_packet[:hi].sum())
    is_imu = dt == 6
    i0, i1 = int(is_imu[:lo].sum()), int(is_imu[:hi].sum())
    imu = batch.imu
    return PacketBatch(
        batch.points.select(slice(p0, p1)),
        ImuSamples(imu.timestamp_ns[i0:i1], imu.gyro[i0:i1], imu.acc[i0:i1]),
        batch.packets[lo:hi],
        {},
    )


def concat_batches(batches: list[PacketBatch]) -> PacketBatch:
    bad: dict[str, int] = {}
    for b in batches:
        _add_counts(bad, b.bad)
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


def frame_starts(
    stamps_ns: np.ndarray, duration_ns: int, state: list | None = None, max_packets: int = 8192
) -> np.ndarray:
    """Indices where a new frame starts when packets with these stamps are cut into frames.

    A frame covers [start, start + duration) of packet stamps on a grid from the first stamp.
    A packet stamped up to one duration before the frame start stays in it (IMU and point stamps
    interleave slightly out of order); a larger jump back (a clock reset, PPS wrap-around) starts
    a new grid. A frame never holds more than `max_packets` packets, whatever the stamps say.
    `state` ([start_ns, packets_in_frame], or [None, 0]) carries the open frame across calls; the
    returned indices include 0 when the first packet opens a new frame.
    """
    stamps = np.asarray(stamps_ns, np.int64)
    if state is None:
        state = [None, 0]
    starts: list[int] = []
    i, n = 0, len(stamps)
    while i < n:
        start, count = state
        if start is None:
            state[0], state[1] = int(stamps[i]), 0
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
            state[1] = count + (k - i)
            t = int(stamps[k])
            if t >= hi:
                state[0] = start + ((t - start) // duration_ns) * duration_ns
            else:
                state[0] = t
            state[1] = 0
            starts.append(k)
            i = k
        else:
            state[1] = count + (j - i)
            i = j
            if state[1] >= max_packets and i < n:
                state[1] = 0
                starts.append(i)
    return np.asarray(sorted(set(starts)), np.int64)


# --- sweeps --------------------------------------------------------------------------------------

# A stamp this far behind the latest one is a clock reset (sensor reboot, or the PPS wrap-around of
# timestamp type 4, which jumps back by one PPS period, 0.9 to 1.1 s, less a packet spacing): the
# sweep grid restarts there rather than calling everything after it late. Well below 0.9 s, well
# above the few ms by which IMU and point stamps interleave.
CLOCK_RESET_NS = 500_000_000


class _SweepCutter:
    """Cuts a stream of points and IMU samples into windows [g + k*d, g + (k+1)*d).

    A window is emitted once a sample two windows later has been seen, so data up to one window
    out of time order still lands in its window; older samples are dropped and counted.
    """

    def __init__(self, duration_ns: int, start_ns: int | None, stats: RecordingStats) -> None:
        if duration_ns <= 0:
            raise FormatError(f"sweep duration must be > 0 ns, got {duration_ns}")
        self.d = int(duration_ns)
        self.origin = start_ns
        self.next_window = 0  # first window not yet emitted
        self.latest = None
        self.points: list[tuple[np.ndarray, LidarPoints]] = []
        self.imu: list[tuple[np.ndarray, ImuSamples]] = []
        self.stats = stats

    def push(self, points: LidarPoints, imu: ImuSamples) -> Iterator[Sweep]:
        stamps = np.concatenate([points.timestamp_ns, imu.timestamp_ns])
        if not len(stamps):
            return
        if self.origin is None:
            self.origin = int(stamps.min())
        reset = self.latest is not None and int(stamps.min()) < self.latest - CLOCK_RESET_NS
        if reset:
            yield from self._split_at_reset(points, imu)
            return
        self.latest = max(int(stamps.max()), self.latest or int(stamps.max()))
        self._add(points, imu)
        yield from self._emit(self._window(self.latest) - 1)

    def _split_at_reset(self, points: LidarPoints, imu: ImuSamples) -> Iterator[Sweep]:
        """Points and IMU after a clock reset open a new grid; before it they go to the old one."""
        latest = self.latest
        before_p = points.timestamp_ns >= latest - CLOCK_RESET_NS
        before_i = imu.timestamp_ns >= latest - CLOCK_RESET_NS
        self._add(points.select(before_p), _imu_select(imu, before_i))
        yield from self._emit(None)
        rest_p, rest_i = points.select(~before_p), _imu_select(imu, ~before_i)
        stamps = np.concatenate([rest_p.timestamp_ns, rest_i.timestamp_ns])
        self.origin, self.next_window, self.latest = int(stamps.min()), 0, None
        yield from self.push(rest_p, rest_i)

    def _window(self, t):
        return (np.asarray(t, np.int64) - self.origin) // self.d

    def _add(self, points: LidarPoints, imu: ImuSamples) -> None:
        wp, wi = self._window(points.timestamp_ns), self._window(imu.timestamp_ns)
        late_p, late_i = wp < self.next_window, wi < self.next_window
        if late_p.any():
            self.stats.late_points += int(late_p.sum())
            points, wp = points.select(~late_p), wp[~late_p]
        if late_i.any():
            self.stats.late_imu += int(late_i.sum())
            imu, wi = _imu_select(imu, ~late_i), wi[~late_i]
        if len(points):
            self.points.append((wp, points))
        if len(imu):
            self.imu.append((wi, imu))

    def flush(self) -> Iterator[Sweep]:
        yield from self._emit(None)

    def _emit(self, last_window: int | None) -> Iterator[Sweep]:
        """Emit every window up to `last_window` inclusive (all of them when None)."""
        if not self.points and not self.imu:
            return
        wp = np.concatenate([w for w, _ in self.points]) if self.points else np.zeros(0, np.int64)
        wi = np.concatenate([w for w, _ in self.imu]) if self.imu else np.zeros(0, np.int64)
        top = int(max(wp.max(initial=-1), wi.max(initial=-1)))
        last = top if last_window is None else min(int(last_window), top)
        if last < self.next_window:
            return
        pts = LidarPoints.concat([p for _, p in self.points])
        imu = ImuSamples.concat([s for _, s in self.imu])
        op, oi = np.argsort(wp, kind="stable"), np.argsort(wi, kind="stable")
        wp, wi, pts, imu = wp[op], wi[oi], pts.select(op), _imu_select(imu, oi)
        windows = np.union1d(wp[wp <= last], wi[wi <= last])
        for w in windows:
            p0, p1 = np.searchsorted(wp, [w, w + 1])
            i0, i1 = np.searchsorted(wi, [w, w + 1])
            start = self.origin + int(w) * self.d
            yield Sweep(
                start,
                start + self.d,
                pts.select(slice(p0, p1)),
                ImuSamples(imu.timestamp_ns[i0:i1], imu.gyro[i0:i1], imu.acc[i0:i1]),
            )
        p_end, i_end = int(np.searchsorted(wp, last + 1)), int(np.searchsorted(wi, last + 1))
        self.points = [(wp[p_end:], pts.select(slice(p_end, None)))] if p_end < len(wp) else []
        self.imu = [(wi[i_end:], _imu_select(imu, slice(i_end, None)))] if i_end < len(wi) else []
        self.next_window = last + 1


def _imu_select(imu: ImuSamples, mask) -> ImuSamples:
    return ImuSamples(imu.timestamp_ns[mask], imu.gyro[mask], imu.acc[mask])


# --- the recording -------------------------------------------------------------------------------


class Recording:
    """A recorded file opened by `open_recording`.

    format: "pcap", "pcapng" or "lvx"; version: the container version ("2.4", "1.0", "1.1.0.0").
    devices: LVX device infos (`rig.lvx.LvxDevice`), empty for pcap.
    stats: what the latest pass (chunks, frames, sweeps) skipped; reset when a pass starts.
    reader: the format's reader (`rig.pcap.PcapReader` or `rig.lvx.LvxReader`).
    """

    def __init__(self, path: Path, reader, format_name: str) -> None:
        self.path = path
        self.format = format_name
        self.reader = reader
        self.version: str = reader.version
        self.devices: tuple = tuple(getattr(reader, "devices", ()))
        self.stats = RecordingStats()

    def begin_pass(self) -> RecordingStats:
        """Reset `stats` for a new pass over the file (the passes below call this)."""
        self.stats = RecordingStats()
        return self.stats

    def chunks(self) -> Iterator[PacketBatch]:
        """Decoded packets in file order, ~1000 datagrams a batch."""
        stats = self.begin_pass()
        for batch in self.reader.chunks():
            stats.add_bad(batch.bad)
            yield batch
        self.end_pass(stats)

    def end_pass(self, stats: RecordingStats) -> None:
        """Add the reader's container-level counts to `stats` once a pass is done."""
        stats.add_bad(self.reader.bad)
        stats.add_skipped(getattr(self.reader, "skipped", {}))

    def frames(self, duration_ns: int = DEFAULT_FRAME_NS) -> Iterator[Frame]:
        """LVX frames as written in the file; for pcap, windows of `duration_ns` of packet stamps
        (the same cut `rig.lvx.LvxWriter` makes)."""
        stats = self.begin_pass()
        if self.format == "lvx":
            for f in self.reader.frames():
                stats.add_bad(f.batch.bad)
                yield Frame(f.index, f.offset, f.batch, f.device_index)
            self.end_pass(stats)
            return
        state: list = [None, 0]
        pending: list[PacketBatch] = []
        index = 0
        for batch in self.reader.chunks():
            stats.add_bad(batch.bad)
            n = len(batch.packets)
            if not n:
                continue
            opens = set(frame_starts(batch.packets["timestamp_ns"], duration_ns, state).tolist())
            for lo, hi in itertools.pairwise(sorted({0, n, *opens})):
                if lo in opens and pending:
                    yield self._frame(index, pending)
                    index += 1
                    pending = []
                pending.append(slice_batch(batch, lo, hi))
        if pending:
            yield self._frame(index, pending)
        self.end_pass(stats)

    @staticmethod
    def _frame(index: int, parts: list[PacketBatch]) -> Frame:
        batch = concat_batches(parts)
        offset = int(batch.packets["offset"][0]) if len(batch.packets) else 0
        return Frame(index, offset, batch, np.zeros(len(batch.packets), np.uint8))

    def sweeps(self, duration_ns: int, start_ns: int | None = None) -> Iterator[Sweep]:
        """Fixed windows [start + k*duration, start + (k+1)*duration) of point and IMU timestamps.

        start_ns: grid origin; None takes the first sample's time. Windows with no sample are
        skipped. Samples more than one window out of time order are dropped and counted in
        `stats.late_points` / `stats.late_imu`; a jump back by more than `CLOCK_RESET_NS`
        restarts the grid there.
        """
        stats = self.begin_pass()
        cutter = _SweepCutter(duration_ns, start_ns, stats)
        for batch in self.reader.chunks():
            stats.add_bad(batch.bad)
            yield from cutter.push(batch.points, batch.imu)
        yield from cutter.flush()
        self.end_pass(stats)

    def close(self) -> None:
        close = getattr(self.reader, "close", None)
        if close is not None:
            close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- the registry --------------------------------------------------------------------------------


def _open_pcap(path: Path, port, strict, point_interval_ns):
    from rig.pcap import PcapReader

    return PcapReader(path, port=port, strict=strict, point_interval_ns=point_interval_ns)


def _open_lvx(path: Path, port, strict, point_interval_ns):
    from rig.lvx import LvxReader

    return LvxReader(path, strict=strict, point_interval_ns=point_interval_ns)


def _is_pcap(head: bytes) -> bool:
    return head[:4] in (
        b"\xd4\xc3\xb2\xa1",  # microseconds, little endian
        b"\xa1\xb2\xc3\xd4",  # microseconds, big endian
        b"\x4d\x3c\xb2\xa1",  # nanoseconds, little endian
        b"\xa1\xb2\x3c\x4d",  # nanoseconds, big endian
    )


def _is_pcapng(head: bytes) -> bool:
    return head[:4] == b"\x0a\x0d\x0d\x0a"


def _is_lvx(head: bytes) -> bool:
    return head[:10] == b"livox_tech"


@dataclass(frozen=True)
class RecordingFormat:
    """One registry entry: how to recognise a format from the file's first 16 bytes, and open it."""

    name: str
    matches: Callable[[bytes], bool]
    open: Callable


READERS: dict[str, RecordingFormat] = {
    "pcap": RecordingFormat("pcap", _is_pcap, _open_pcap),
    "pcapng": RecordingFormat("pcapng", _is_pcapng, _open_pcap),
    "lvx": RecordingFormat("lvx", _is_lvx, _open_lvx),
}


def detect_format(path: str | os.PathLike) -> str:
    """The registry name of the file's format, from its magic bytes (the suffix is not trusted)."""
    path = Path(path)
    with open(path, "rb") as f:
        head = f.read(16)
    for name, fmt in READERS.items():
        if fmt.matches(head):
            return name
    raise FormatError(
        f"expected a pcap, pcapng or LVX file, got {path.name!r} starting with "
        f"{head[:10].hex(' ') or 'nothing (empty file)'}",
        0,
    )


def open_recording(
    path: str | os.PathLike,
    *,
    port: int | None = None,
    strict: bool = True,
    point_interval_ns: int | None = None,
) -> Recording:
    """Open a pcap, pcapng or LVX (v1.0, v1.1) recording of Livox SDK-1 packets.

    port: pcap only, the UDP destination port of the Livox data (the SDK's data port is 56001);
    None keeps every UDP datagram that looks like a Livox packet (protocol version 5, a known
    data type), and counts the rest as skipped. With a port, every datagram to it must be valid.
    strict: raise FormatError / PacketError (with the byte offset) on the first malformed record
    or packet; otherwise skip and count them in `Recording.stats` and carry on.
    point_interval_ns: time between samples; None takes the data type's default.
    """
    path = Path(path)
    name = detect_format(path)
    reader = READERS[name].open(path, port, strict, point_interval_ns)
    return Recording(path, reader, reader.format if name != "lvx" else "lvx")


# --- summary (lead-inspect) ----------------------------------------------------------------------


class Summary:
    """Aggregates what `lead-inspect` reports, one `PacketBatch` at a time (memory bounded).

    Angles are extents of the real returns: azimuth atan2(y, x), elevation atan2(z, hypot(x, y)),
    in degrees. Extents and ranges are tracked as extremes of monotonic stand-ins (y/x while
    every x > 0, z/hypot, x^2+y^2+z^2), so no trigonometry runs per point.
    """

    def __init__(self) -> None:
        self.data_types = np.zeros(256, np.int64)
        self.timestamp_types = np.zeros(256, np.int64)
        self.tags = np.zeros(256, np.int64)
        self.point_slots = 0
        self.points = 0
        self.xyz_sum = np.zeros(3, np.float64)
        self.r2 = [math.inf, -math.inf]
        self.extent = [[math.inf, -math.inf] for _ in range(3)]  # x, y, z of the real returns
        self.az_ratio = [math.inf, -math.inf]  # y/x, valid while every x > 0
        self.az_deg = [math.inf, -math.inf]  # exact atan2, for chunks with some x <= 0
        self.el_ratio = [math.inf, -math.inf]  # z / hypot(x, y)
        self.first_packet = None
        self.first_stamp = None
        self.last_stamp = None
        self.last_point_slots = 0
        self.spacing: dict[int, int] = {}
        self.imu_first = None

    def add(self, batch: PacketBatch) -> None:
        pk = batch.packets
        if not len(pk):
            return
        if self.first_packet is None:
            self.first_packet = pk[0]
        self.data_types += np.bincount(pk["data_type"], minlength=256)
        self.timestamp_types += np.bincount(pk["timestamp_type"], minlength=256)
        if self.imu_first is None and len(batch.imu):
            self.imu_first = (
                int(batch.imu.timestamp_ns[0]),
                batch.imu.gyro[0].tolist(),
                batch.imu.acc[0].tolist(),
            )
        point_pk = pk[pk["data_type"] != 6]
        if len(point_pk):
            stamps = point_pk["timestamp_ns"]
            if self.last_stamp is not None:
                stamps_d = np.diff(np.concatenate([[self.last_stamp], stamps]))
            else:
                stamps_d = np.diff(stamps)
                self.first_stamp = int(stamps[0])
            values, counts = np.unique(stamps_d, return_counts=True)
            for v, c in zip(values.tolist(), counts.tolist()):
                self.spacing[v] = self.spacing.get(v, 0) + c
            self.last_stamp = int(stamps[-1])
            # Slots of the last point packet (LVX v1.0 packages hold 100 whatever their type).
            self.last_point_slots = len(batch.points) // len(point_pk)
        self._add_points(batch.points)

    def _add_points(self, pts: LidarPoints) -> None:
        n = len(pts)
        if not n:
            return
        self.point_slots += n
        valid = pts.valid
        n_valid = int(np.count_nonzero(valid))
        self.points += n_valid
        if not n_valid:
            return
        self.tags += tag_counts(pts.tag)
        if n_valid < n:
            self.tags -= np.bincount(pts.tag[~valid], minlength=256)
        # Contiguous x, y, z rows reduce several times faster than strided columns. No-return
        # slots are (0, 0, 0): they add nothing to the sums, and as NaN the fmin / fmax
        # reductions skip them (masked `where=` reductions are slow).
        c = np.ascontiguousarray(pts.xyz.T)
        # float64 sums: float32 ones would make the mean depend on how the file is chunked.
        self.xyz_sum += np.add.reduce(c, axis=1, dtype=np.float64).tolist()
        if n_valid < n:
            c[:, ~valid] = np.nan
        lo, hi = np.fmin.reduce(c, axis=1).tolist(), np.fmax.reduce(c, axis=1).tolist()
        for extent, a, b in zip(self.extent, lo, hi):
            _extend(extent, a, b)
        x, y, z = c
        rho2 = x * x
        rho2 += y * y
        r2 = rho2 + z * z
        _extend(self.r2, float(np.fmin.reduce(r2)), float(np.fmax.reduce(r2)))
        with np.errstate(divide="ignore", invalid="ignore"):
            el = z / np.sqrt(rho2)
            _extend(self.el_ratio, float(np.fmin.reduce(el)), float(np.fmax.reduce(el)))
            if lo[0] > 0.0:
                ratio = y / x
                _extend(self.az_ratio, float(np.fmin.reduce(ratio)), float(np.fmax.reduce(ratio)))
            else:
                az = np.degrees(np.arctan2(y[valid], x[valid]))
                _extend(self.az_deg, float(az.min()), float(az.max()))

    def result(self, rec: Recording) -> dict:
        """The lead-inspect JSON object (see `cli.inspect_main`)."""
        dt = self.data_types
        point_packets = int(dt.sum() - dt[6])
        first = self.first_packet
        # A jump back (PPS wrap-around of timestamp type 4, a clock reset) is no packet spacing:
        # the duration is the sum of the forward steps, last - first for a monotonic clock.
        forward = {v: c for v, c in self.spacing.items() if v >= 0}
        jumps_back = sum(c for v, c in self.spacing.items() if v < 0)
        duration_ns = sum(v * c for v, c in forward.items())
        stats = rec.stats
        out = {
            "path": str(rec.path),
            "format": rec.format,
            "version": rec.version,
            "devices": [_device_dict(d) for d in rec.devices],
            "packets": int(dt.sum()),
            "point_packets": point_packets,
            "imu_packets": int(dt[6]),
            "data_types": {str(i): int(c) for i, c in enumerate(dt) if c},
            "timestamp_type": None if first is None else int(first["timestamp_type"]),
            "timestamp_types": {str(i): int(c) for i, c in enumerate(self.timestamp_types) if c},
            "point_slots": self.point_slots,
            "points": self.points,
            "zero_points": self.point_slots - self.points,
            "tags": {f"0x{i:02x}": int(c) for i, c in enumerate(self.tags) if c},
            "first_stamp_ns": self.first_stamp,
            "last_stamp_ns": self.last_stamp,
            "duration_s": duration_ns / 1e9,
            "point_rate_hz": (
                (self.point_slots - self.last_point_slots) / (duration_ns / 1e9)
                if duration_ns > 0
                else None
            ),
            "packet_spacing_ns": _spacing(forward),
            "time_jumps_back": jumps_back,
            "mean_xyz": (self.xyz_sum / self.points).tolist() if self.points else None,
            "range_m": [math.sqrt(v) for v in self.r2] if self.points else None,
            "extent_m": dict(zip("xyz", self.extent, strict=True)) if self.points else None,
            "fov_deg": self._fov() if self.points else None,
            "status": None,
            "imu_first": None,
            "bad_packets": {"count": stats.bad_count, "by_reason": dict(sorted(stats.bad.items()))},
            "skipped": {
                "count": sum(stats.skipped.values()),
                "by_kind": dict(sorted(stats.skipped.items())),
            },
        }
        if first is not None:
            word = int(first["status"])
            status = LidarStatus.from_word(word).__dict__.copy()
            out["status"] = {"word": f"0x{word:08x}", **status}
        if self.imu_first is not None:
            t, gyro, acc = self.imu_first
            out["imu_first"] = {"timestamp_ns": t, "gyro_rad_s": gyro, "acc_g": acc}
        return out

    def _fov(self) -> dict:
        az = [math.inf, -math.inf]
        if self.az_ratio[0] <= self.az_ratio[1]:
            _extend(az, *(math.degrees(math.atan(v)) for v in self.az_ratio))
        if self.az_deg[0] <= self.az_deg[1]:
            _extend(az, *self.az_deg)
        el = [math.degrees(math.atan(v)) for v in self.el_ratio]
        return {
            "azimuth": az,
            "elevation": el,
            "horizontal": az[1] - az[0],
            "vertical": el[1] - el[0],
        }


def tag_counts(tags: np.ndarray) -> np.ndarray:
    """(256,) int64 count of each tag byte value.

    A recording uses few tag values, so rather than a bincount (which widens every byte to an
    index) the bits that vary are found with two reductions and each possible value is counted
    with one compare; more than 4 varying bits fall back to bincount."""
    tags = np.asarray(tags, np.uint8)
    if len(tags) < 4096:
        return np.bincount(tags, minlength=256).astype(np.int64)
    always = int(np.bitwise_and.reduce(tags))
    varying = int(np.bitwise_or.reduce(tags)) & ~always
    bits = [1 << i for i in range(8) if varying >> i & 1]
    if len(bits) > 4:
        return np.bincount(tags, minlength=256).astype(np.int64)
    out = np.zeros(256, np.int64)
    for subset in range(1 << len(bits)):
        value = always | sum(b for j, b in enumerate(bits) if subset >> j & 1)
        out[value] = np.count_nonzero(tags == value)
    return out


def _extend(extent: list[float], lo: float, hi: float) -> None:
    extent[0] = min(extent[0], lo)
    extent[1] = max(extent[1], hi)


def _spacing(hist: dict[int, int]) -> dict | None:
    if not hist:
        return None
    values = np.array(sorted(hist), np.int64)
    counts = np.array([hist[v] for v in values.tolist()], np.int64)
    cum = np.cumsum(counts)
    total = int(cum[-1])
    lo = values[np.searchsorted(cum, (total + 1) // 2)]
    hi = values[np.searchsorted(cum, total // 2 + 1)]
    return {
        "median": (int(lo) + int(hi)) / 2,
        "min": int(values[0]),
        "max": int(values[-1]),
        "count": total,
    }


def _device_dict(device) -> dict:
    return dict(device.__dict__)


def summarize(rec: Recording, batches: Iterable[PacketBatch] | None = None) -> dict:
    """One pass over `rec.chunks()` (or the given batches of it) into the lead-inspect object."""
    summary = Summary()
    for batch in rec.chunks() if batches is None else batches:
        summary.add(batch)
    return summary.result(rec)
