"""The `lead-inspect` summary of a recording, aggregated one `PacketBatch` at a time.

`summarize(rec)` makes one pass over the recording and returns the JSON object `lead-inspect
--json` prints: packets by data type and timestamp type, real and no-return points, tags, stamps
and packet spacing, extents, range and field of view, the status word, bad and skipped traffic.
Memory stays bounded whatever the recording's length.

For a bag, a packet is a message of the Livox topic or its IMU topic (`rig.ros.reader`): the
point keys mean what they mean for a pcap, the SDK-1 ones (data and timestamp types, status
word) are empty, and "topics" lists every topic of the bag with "lidar_topic", "imu_topic" and
"point_times" (where the points' times came from) beside it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from rig.livox import DataType, LidarPoints, LidarStatus, PacketBatch
from rig.recording.lvx_format import LvxDevice
from rig.recording.reader import Recording
from rig.ros.reader import BagReader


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
        self.first_packet: np.void | None = None  # a PACKET_RECORD row
        self.first_stamp: int | None = None
        self.last_stamp: int | None = None
        self.last_point_slots = 0
        self.spacing: dict[int, int] = {}
        self.imu_first: tuple[int, list[float], list[float]] | None = None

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
        point_pk = pk[pk["data_type"] != DataType.IMU]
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
        # Contiguous x, y, z rows reduce faster than strided columns. No-return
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
        with np.errstate(over="ignore"):  # a bag's float coordinates may be anything
            rho2 = x * x
            rho2 += y * y
            r2 = rho2 + z * z
        _extend(self.r2, float(np.fmin.reduce(r2)), float(np.fmax.reduce(r2)))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            el = z / np.sqrt(rho2)
            _extend(self.el_ratio, float(np.fmin.reduce(el)), float(np.fmax.reduce(el)))
            if lo[0] > 0.0:
                ratio = y / x
                _extend(self.az_ratio, float(np.fmin.reduce(ratio)), float(np.fmax.reduce(ratio)))
            else:
                az = np.degrees(np.arctan2(y[valid], x[valid]))
                _extend(self.az_deg, float(az.min()), float(az.max()))

    def result(self, rec: Recording) -> dict[str, Any]:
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
        if isinstance(rec.reader, BagReader):
            bag = rec.reader
            out.update(data_types={}, timestamp_type=None, timestamp_types={}, status=None)
            out["lidar_topic"] = {"topic": bag.lidar.name, "type": bag.lidar.msgtype}
            out["imu_topic"] = None if bag.imu is None else bag.imu.name
            out["point_times"] = bag.point_times
            out["topics"] = bag.topic_table()
        return out

    def _fov(self) -> dict[str, Any]:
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


def _spacing(hist: dict[int, int]) -> dict[str, float] | None:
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


def _device_dict(device: LvxDevice) -> dict[str, Any]:
    return dict(device.__dict__)


def summarize(rec: Recording, batches: Iterable[PacketBatch] | None = None) -> dict[str, Any]:
    """One pass over `rec.chunks()` (or the given batches of it) into the lead-inspect object."""
    summary = Summary()
    for batch in rec.chunks() if batches is None else batches:
        summary.add(batch)
    return summary.result(rec)
