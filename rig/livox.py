"""Livox SDK-1 UDP packets (protocol version 5): point data types 0 to 8 and IMU packets.

Every datagram is an 18-byte little-endian header followed by a fixed number of fixed-size samples
(see `DATA_TYPES`). Decoding is vectorised: a whole batch of datagrams lying in one buffer (a chunk of
a pcap or LVX file, or datagrams collected by the receiver) is decoded with numpy, no per-point
Python. Points come out in metres in the LiDAR frame (x forward, y left, z up, as the sensor
reports them); spherical types are converted the way the Livox driver does.

Times are integer nanoseconds. The packet stamp belongs to the packet's first sample; later samples
follow at the sensor's point interval, and all returns of a multi-return sample share its time.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np

from rig.errors import PacketError
from rig.timebase import gps_stamp_to_ns, gps_stamp_valid

DEVICE_TYPE_TELE15 = 2  # the Tele-15's SDK-1 device type (discovery broadcasts, LVX device infos)
HEADER_SIZE = 18
PROTOCOL_VERSION = 5

# Sample period of one firing, per data type family. Tele-15/Horizon/Avia: the real capture's median
# packet spacing is exactly 96 x 4160 ns (the driver's nominal 4167 ns is a rounding of 1/240 kHz).
POINT_INTERVAL_NS_MID = 10_000
POINT_INTERVAL_NS_EXTENDED = 4_160


class DataType(IntEnum):
    CARTESIAN = 0
    SPHERICAL = 1
    EXTEND_CARTESIAN = 2
    EXTEND_SPHERICAL = 3
    DUAL_EXTEND_CARTESIAN = 4
    DUAL_EXTEND_SPHERICAL = 5
    IMU = 6
    TRIPLE_EXTEND_CARTESIAN = 7
    TRIPLE_EXTEND_SPHERICAL = 8


class TimestampType(IntEnum):
    NO_SYNC = 0  # ns since power-on
    PTP = 1  # ns on the PTP master's clock
    RESERVED = 2
    GPS = 3  # UTC struct: year-2000, month, day, hour, u32 microseconds within the hour
    PPS = 4  # ns since the last PPS edge


_CART = [("x", "<i4"), ("y", "<i4"), ("z", "<i4"), ("reflectivity", "u1")]
_CART_TAG = [*_CART, ("tag", "u1")]
_SPH_RET_TAG = [("depth", "<u4"), ("reflectivity", "u1"), ("tag", "u1")]
_ANGLES = [("theta", "<u2"), ("phi", "<u2")]


@dataclass(frozen=True)
class DataTypeInfo:
    """Layout of one data type: `samples` per packet, each carrying `returns` returns."""

    data_type: DataType
    samples: int
    returns: int
    sample_dtype: np.dtype
    spherical: bool
    has_tag: bool
    point_interval_ns: int

    @property
    def sample_size(self) -> int:
        return self.sample_dtype.itemsize

    @property
    def payload_size(self) -> int:
        return HEADER_SIZE + self.samples * self.sample_size

    @property
    def points_per_packet(self) -> int:
        return self.samples * self.returns


def _info(dt, samples, returns, fields, spherical, has_tag, interval) -> DataTypeInfo:
    return DataTypeInfo(
        DataType(dt), samples, returns, np.dtype(fields), spherical, has_tag, interval
    )


_EXT = POINT_INTERVAL_NS_EXTENDED
DATA_TYPES: dict[int, DataTypeInfo] = {
    0: _info(0, 100, 1, _CART, False, False, POINT_INTERVAL_NS_MID),
    1: _info(
        1,
        100,
        1,
        [("depth", "<u4"), *_ANGLES, ("reflectivity", "u1")],
        True,
        False,
        POINT_INTERVAL_NS_MID,
    ),
    2: _info(2, 96, 1, _CART_TAG, False, True, _EXT),
    3: _info(
        3,
        96,
        1,
        [("depth", "<u4"), *_ANGLES, ("reflectivity", "u1"), ("tag", "u1")],
        True,
        True,
        _EXT,
    ),
    4: _info(4, 48, 2, [("ret", _CART_TAG, (2,))], False, True, _EXT),
    5: _info(5, 48, 2, [*_ANGLES, ("ret", _SPH_RET_TAG, (2,))], True, True, _EXT),
    6: _info(6, 1, 1, [("gyro", "<f4", (3,)), ("acc", "<f4", (3,))], False, False, 0),
    7: _info(7, 30, 3, [("ret", _CART_TAG, (3,))], False, True, _EXT),
    8: _info(8, 30, 3, [*_ANGLES, ("ret", _SPH_RET_TAG, (3,))], True, True, _EXT),
}

HEADER_DTYPE = np.dtype(
    [
        ("version", "u1"),
        ("slot", "u1"),
        ("id", "u1"),
        ("rsvd", "u1"),
        ("status", "<u4"),
        ("timestamp_type", "u1"),
        ("data_type", "u1"),
        ("timestamp", "<u8"),
    ]
)
assert HEADER_DTYPE.itemsize == HEADER_SIZE

# One row per decoded packet, in input order.
PACKET_RECORD = np.dtype(
    [
        ("offset", "<i8"),  # byte offset of the datagram in its source
        ("slot", "u1"),
        ("id", "u1"),
        ("status", "<u4"),
        ("timestamp_type", "u1"),
        ("data_type", "u1"),
        ("timestamp_ns", "<i8"),
    ]
)


def packet_dtype(info: DataTypeInfo) -> np.dtype:
    """The whole datagram of one data type as one numpy record: header fields plus `samples`."""
    return np.dtype([*HEADER_DTYPE.descr, ("samples", info.sample_dtype, (info.samples,))])


def _payload_sizes() -> np.ndarray:
    sizes = np.zeros(256, np.int64)
    for dt, info in DATA_TYPES.items():
        sizes[dt] = info.payload_size
    return sizes


PAYLOAD_SIZE_BY_TYPE = _payload_sizes()  # 0 for unknown data types
MAX_PAYLOAD_SIZE = int(PAYLOAD_SIZE_BY_TYPE.max())


# --- records -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class LidarPoints:
    """Decoded returns, one row per point slot (no-return slots included, flagged by `valid`)."""

    xyz: np.ndarray  # (N, 3) float32, metres, LiDAR frame; (0, 0, 0) where there was no return
    reflectivity: np.ndarray  # (N,) uint8, 0-150 diffuse 0-100 %, 151-255 retro-reflectors
    tag: np.ndarray  # (N,) uint8, the raw tag byte (0 for data types 0/1 that carry none)
    return_index: np.ndarray  # (N,) uint8, the return's place in its sample (0, 1, 2 for triple)
    timestamp_ns: np.ndarray  # (N,) int64, time of the firing
    valid: np.ndarray  # (N,) bool, False for no-return slots

    def __len__(self) -> int:
        return len(self.timestamp_ns)

    @property
    def return_number(self) -> np.ndarray:
        """Tag bits 5-4: 0 is the internal coaxial return, 1-3 the first to third real return."""
        return (self.tag >> 4) & 3

    @property
    def noise_intensity(self) -> np.ndarray:
        """Tag bits 3-2, noise judged by intensity: 0 normal, 1 high (dust), 2 moderate (rain, fog)."""
        return (self.tag >> 2) & 3

    @property
    def noise_spatial(self) -> np.ndarray:
        """Tag bits 1-0, noise judged by position: 0 normal, 1 high, 2 moderate, 3 low confidence."""
        return self.tag & 3

    def select(self, index: np.ndarray | slice) -> LidarPoints:
        """The points at `index` (a boolean mask, indices or a slice)."""
        return LidarPoints(
            self.xyz[index],
            self.reflectivity[index],
            self.tag[index],
            self.return_index[index],
            self.timestamp_ns[index],
            self.valid[index],
        )

    @staticmethod
    def empty() -> LidarPoints:
        return LidarPoints(
            np.zeros((0, 3), np.float32),
            np.zeros(0, np.uint8),
            np.zeros(0, np.uint8),
            np.zeros(0, np.uint8),
            np.zeros(0, np.int64),
            np.zeros(0, bool),
        )

    @staticmethod
    def concat(parts: list[LidarPoints]) -> LidarPoints:
        parts = [p for p in parts if len(p)]
        if not parts:
            return LidarPoints.empty()
        if len(parts) == 1:
            return parts[0]
        return LidarPoints(*(np.concatenate([getattr(p, f) for p in parts]) for f in _POINT_FIELDS))


_POINT_FIELDS = ("xyz", "reflectivity", "tag", "return_index", "timestamp_ns", "valid")


@dataclass(frozen=True)
class ImuSamples:
    """IMU packets (data type 6). gyro: (N, 3) float32 rad/s; acc: (N, 3) float32 in g; IMU frame."""

    timestamp_ns: np.ndarray
    gyro: np.ndarray
    acc: np.ndarray

    def __len__(self) -> int:
        return len(self.timestamp_ns)

    def select(self, index: np.ndarray | slice) -> ImuSamples:
        """The samples at `index` (a boolean mask, indices or a slice)."""
        return ImuSamples(self.timestamp_ns[index], self.gyro[index], self.acc[index])

    @staticmethod
    def empty() -> ImuSamples:
        return ImuSamples(
            np.zeros(0, np.int64), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
        )

    @staticmethod
    def concat(parts: list[ImuSamples]) -> ImuSamples:
        parts = [p for p in parts if len(p)]
        if not parts:
            return ImuSamples.empty()
        if len(parts) == 1:
            return parts[0]
        return ImuSamples(
            np.concatenate([p.timestamp_ns for p in parts]),
            np.concatenate([p.gyro for p in parts]),
            np.concatenate([p.acc for p in parts]),
        )


@dataclass(frozen=True)
class PacketBatch:
    """The result of decoding a batch of datagrams.

    packets: (P,) PACKET_RECORD, one row per good datagram in input order (point and IMU alike).
    bad: datagrams skipped in lenient mode, by reason ("truncated", "version", "data_type",
    "length", "timestamp").
    """

    points: LidarPoints
    imu: ImuSamples
    packets: np.ndarray
    bad: dict[str, int] = field(default_factory=dict)

    @property
    def bad_count(self) -> int:
        return sum(self.bad.values())


# --- status word ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class LidarStatus:
    """The 32-bit status word (err_code) of a LiDAR packet, bit field from the least significant bit."""

    temp_status: int  # 0 normal, 1 high or low, 2 extremely high or low
    volt_status: int  # 0 normal, 1 high, 2 extremely high
    motor_status: int  # 0 normal, 1 warning, 2 error
    dirty_warn: int  # 0 clean, 1 dirty or blocked
    firmware_err: int  # 1 needs upgrade
    pps_status: int  # 1 PPS signal OK
    device_status: int  # 1 near the end of service life
    fan_status: int  # 1 fan warning
    self_heating: int  # sources disagree on the polarity; reported raw
    ptp_status: int  # 1 IEEE 1588 signal OK
    time_sync_status: int  # 0 none, 1 PTP, 2 GPS, 3 PPS, 4 abnormal
    system_status: int  # 0 normal, 1 warning, 2 error

    @staticmethod
    def from_word(word: int) -> LidarStatus:
        w = int(word)
        return LidarStatus(
            temp_status=w & 3,
            volt_status=(w >> 2) & 3,
            motor_status=(w >> 4) & 3,
            dirty_warn=(w >> 6) & 3,
            firmware_err=(w >> 8) & 1,
            pps_status=(w >> 9) & 1,
            device_status=(w >> 10) & 1,
            fan_status=(w >> 11) & 1,
            self_heating=(w >> 12) & 1,
            ptp_status=(w >> 13) & 1,
            time_sync_status=(w >> 14) & 7,
            system_status=(w >> 30) & 3,
        )

    def to_word(self) -> int:
        return (
            self.temp_status
            | self.volt_status << 2
            | self.motor_status << 4
            | self.dirty_warn << 6
            | self.firmware_err << 8
            | self.pps_status << 9
            | self.device_status << 10
            | self.fan_status << 11
            | self.self_heating << 12
            | self.ptp_status << 13
            | self.time_sync_status << 14
            | self.system_status << 30
        )


# --- timestamps ----------------------------------------------------------------------------------


def stamps_to_ns(raw: np.ndarray, timestamp_type: np.ndarray) -> np.ndarray:
    """Raw u64 packet stamps to int64 ns: types 0, 1, 4 are already ns, type 3 is the UTC struct."""
    raw = np.asarray(raw, np.uint64)
    out = raw.astype(np.int64)
    gps = np.asarray(timestamp_type) == TimestampType.GPS
    if gps.any():
        out[gps] = gps_stamp_to_ns(raw[gps])
    return out


# --- decoding ------------------------------------------------------------------------------------


def gather_rows(raw: np.ndarray, offsets: np.ndarray, width: int) -> np.ndarray:
    """Copy `width` bytes starting at each offset into an (n, width) uint8 array."""
    if len(offsets) == 0:
        return np.zeros((0, width), np.uint8)
    return byte_window(raw, width)[offsets].view(np.uint8).reshape(len(offsets), width)


def byte_window(raw: np.ndarray, width: int) -> np.ndarray:
    """A sliding window of `width`-byte void items over `raw`: indexing it with offsets copies each
    datagram as one memcpy (a byte-wise fancy index would build an n x width index array)."""
    return np.ndarray(
        shape=(raw.size - width + 1,), dtype=np.dtype((np.void, width)), buffer=raw, strides=(1,)
    )


_BAD_MESSAGES = {
    "truncated": "datagram of {length} bytes is shorter than the 18-byte Livox header",
    "version": "Livox packet version {version}, expected 5",
    "data_type": "unknown Livox data type {data_type}, expected 0 to 8",
    "length": "Livox data type {data_type} needs a {expected}-byte datagram, got {length} bytes",
    "timestamp": "Livox timestamp type {timestamp_type} with stamp 0x{timestamp:016x} is not a valid time",
}


def _as_uint8(buf: bytes | bytearray | memoryview | np.ndarray) -> np.ndarray:
    if isinstance(buf, np.ndarray):
        return buf.reshape(-1).view(np.uint8)
    return np.frombuffer(buf, np.uint8)


def decode_datagrams(
    buf: bytes | bytearray | memoryview | np.ndarray,
    offsets: np.ndarray,
    lengths: np.ndarray,
    *,
    strict: bool = True,
    base_offset: int = 0,
    point_interval_ns: int | None = None,
) -> PacketBatch:
    """Decode the datagrams `buf[offsets[i] : offsets[i] + lengths[i]]`.

    strict: raise PacketError for the first bad datagram (naming its byte offset, `base_offset`
    plus its offset in `buf`); otherwise skip bad datagrams and count them by reason.
    point_interval_ns: time between samples; None takes the data type's default.
    """
    raw = _as_uint8(buf)
    offsets = np.asarray(offsets, np.int64)
    lengths = np.asarray(lengths, np.int64)
    if len(offsets) and (offsets.min() < 0 or (offsets + lengths).max() > raw.size):
        raise PacketError(f"datagram extends past the end of its {raw.size}-byte buffer")

    bad: dict[str, int] = {}
    ok = lengths >= HEADER_SIZE
    reasons = [("truncated", ~ok)]
    hdr = np.zeros(len(offsets), HEADER_DTYPE)
    hdr[ok] = gather_rows(raw, offsets[ok], HEADER_SIZE).view(HEADER_DTYPE).reshape(-1)
    version_bad = ok & (hdr["version"] != PROTOCOL_VERSION)
    type_bad = ok & ~version_bad & (PAYLOAD_SIZE_BY_TYPE[hdr["data_type"]] == 0)
    length_bad = ok & ~version_bad & ~type_bad & (PAYLOAD_SIZE_BY_TYPE[hdr["data_type"]] != lengths)
    tt = hdr["timestamp_type"]
    ts_bad = (
        ok & ~version_bad & ~type_bad & ~length_bad & ((tt == TimestampType.RESERVED) | (tt > 4))
    )
    gps = ok & (tt == TimestampType.GPS)
    if gps.any():
        ts_bad |= gps & ~version_bad & ~type_bad & ~length_bad & ~gps_stamp_valid(hdr["timestamp"])
    reasons += [
        ("version", version_bad),
        ("data_type", type_bad),
        ("length", length_bad),
        ("timestamp", ts_bad),
    ]

    good = ok & ~version_bad & ~type_bad & ~length_bad & ~ts_bad
    if not good.all():
        if strict:
            first = int(np.flatnonzero(~good)[0])
            for reason, mask in reasons:
                if mask[first]:
                    h = hdr[first]
                    msg = _BAD_MESSAGES[reason].format(
                        length=int(lengths[first]),
                        version=int(h["version"]),
                        data_type=int(h["data_type"]),
                        expected=int(PAYLOAD_SIZE_BY_TYPE[h["data_type"]]),
                        timestamp_type=int(h["timestamp_type"]),
                        timestamp=int(h["timestamp"]),
                    )
                    raise PacketError(msg, base_offset + int(offsets[first]))
        for reason, mask in reasons:
            n = int(mask.sum())
            if n:
                bad[reason] = n

    idx = np.flatnonzero(good)
    hdr = hdr[idx]
    offsets = offsets[idx]
    packets = np.zeros(len(idx), PACKET_RECORD)
    packets["offset"] = offsets + base_offset
    for name in ("slot", "id", "status", "timestamp_type", "data_type"):
        packets[name] = hdr[name]
    packets["timestamp_ns"] = stamps_to_ns(hdr["timestamp"], hdr["timestamp_type"])

    point_parts: list[tuple[np.ndarray, LidarPoints]] = []
    imu = ImuSamples.empty()
    for dt in np.unique(packets["data_type"]):
        info = DATA_TYPES[int(dt)]
        sel = np.flatnonzero(packets["data_type"] == dt)
        rows = byte_window(raw, info.payload_size)[offsets[sel]]
        stamps = packets["timestamp_ns"][sel]
        if info.data_type == DataType.IMU:
            s = rows.view(packet_dtype(info)).reshape(-1)["samples"][:, 0]
            imu = ImuSamples(stamps, s["gyro"].astype(np.float32), s["acc"].astype(np.float32))
        else:
            interval = info.point_interval_ns if point_interval_ns is None else point_interval_ns
            point_parts.append((sel, _decode_points(info, rows, stamps, interval)))

    if len(point_parts) == 1:
        points = point_parts[0][1]
    elif not point_parts:
        points = LidarPoints.empty()
    else:
        # Several point data types in one batch: restore input order, packet by packet.
        points = LidarPoints.concat([p for _, p in point_parts])
        pkt_of_point = np.concatenate(
            [
                np.repeat(sel, DATA_TYPES[int(packets["data_type"][sel[0]])].points_per_packet)
                for sel, _ in point_parts
            ]
        )
        points = points.select(np.argsort(pkt_of_point, kind="stable"))
    return PacketBatch(points, imu, packets, bad)


def _strided(rows: np.ndarray, info: DataTypeInfo, name: str, shape_tail: tuple = ()) -> np.ndarray:
    """A per-return field of every point as a strided view (n_packets, samples, returns, *tail).

    Views straight into the datagram rows, so the conversions below make one pass each."""
    fields = _fields(info.sample_dtype)
    if info.returns == 1:
        base, ret_stride = fields[name][1], 0
        dtype = np.dtype(fields[name][0])
    else:
        ret = fields["ret"][0].base
        ret_fields = _fields(ret)
        base, ret_stride = fields["ret"][1] + ret_fields[name][1], ret.itemsize
        dtype = np.dtype(ret_fields[name][0])
    if shape_tail:
        dtype = np.dtype("<i4")
    return np.ndarray(
        shape=(rows.shape[0], info.samples, info.returns, *shape_tail),
        dtype=dtype,
        buffer=rows,
        offset=HEADER_SIZE + base,
        strides=(info.payload_size, info.sample_size, ret_stride, *((4,) if shape_tail else ())),
    )


def _fields(dtype: np.dtype) -> Mapping[str, tuple[Any, ...]]:
    """The fields of a structured dtype: name -> (dtype, offset[, title])."""
    fields = dtype.fields
    if fields is None:
        raise PacketError(f"expected a structured dtype, got {dtype}")
    return fields


def _angle(rows: np.ndarray, info: DataTypeInfo, name: str) -> np.ndarray:
    """Shared zenith/azimuth of each sample, radians, (n_packets, samples, 1)."""
    raw = np.ndarray(
        shape=(rows.shape[0], info.samples, 1),
        dtype="<u2",
        buffer=rows,
        offset=HEADER_SIZE + _fields(info.sample_dtype)[name][1],
        strides=(info.payload_size, info.sample_size, 0),
    )
    return raw.astype(np.float32) * np.float32(np.pi / 18000.0)


def _decode_points(
    info: DataTypeInfo, rows: np.ndarray, stamps: np.ndarray, interval: int
) -> LidarPoints:
    """rows: (n_packets,) void records of one data type, contiguous."""
    n, s, r = rows.shape[0], info.samples, info.returns
    xyz: np.ndarray
    if info.spherical:
        depth_mm = _strided(rows, info, "depth")
        depth = depth_mm.astype(np.float32) * np.float32(1e-3)
        theta, phi = _angle(rows, info, "theta"), _angle(rows, info, "phi")
        sin_t = np.sin(theta)
        grid = np.empty((n, s, r, 3), np.float32)
        np.multiply(depth, sin_t * np.cos(phi), out=grid[..., 0])
        np.multiply(depth, sin_t * np.sin(phi), out=grid[..., 1])
        np.multiply(depth, np.cos(theta), out=grid[..., 2])
        xyz = grid.reshape(-1, 3)
        valid = (depth_mm != 0).reshape(-1)
        xyz[~valid] = 0.0
    else:
        # The 18-byte header leaves the int32 coordinates unaligned, which sends numpy's casts
        # down slow buffered loops: copy each x, y, z triple (12 bytes) into an aligned array first.
        x = _strided(rows, info, "x")
        offset = x.ctypes.data - rows.ctypes.data
        triples = np.ndarray(x.shape, np.dtype((np.void, 12)), rows, offset, x.strides)
        ints = triples.copy().view("<i4").reshape(-1, 3)
        nz = ints[:, 0] | ints[:, 1]
        nz |= ints[:, 2]
        valid = nz != 0
        xyz = ints.astype(np.float32)
        xyz *= np.float32(1e-3)
    refl = _strided(rows, info, "reflectivity").reshape(-1)
    tag = _strided(rows, info, "tag").reshape(-1) if info.has_tag else np.zeros(n * s * r, np.uint8)
    t = stamps[:, None] + np.arange(s, dtype=np.int64)[None, :] * interval
    timestamp = np.repeat(t.reshape(-1), r) if r > 1 else t.reshape(-1)
    return_index = np.tile(np.arange(r, dtype=np.uint8), n * s)
    return LidarPoints(xyz, refl, tag, return_index, timestamp, valid)


def decode_packet(
    payload: bytes, *, strict: bool = True, point_interval_ns: int | None = None
) -> PacketBatch:
    """Decode one datagram."""
    return decode_datagrams(
        payload,
        np.array([0]),
        np.array([len(payload)]),
        strict=strict,
        point_interval_ns=point_interval_ns,
    )


def packet_sizes(buf: bytes | np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """The datagram size implied by the data type byte at each offset (0 where unknown)."""
    raw = _as_uint8(buf)
    return PAYLOAD_SIZE_BY_TYPE[raw[np.asarray(offsets, np.int64) + 9]]


# --- encoding ------------------------------------------------------------------------------------


def encode_packets(
    data_type: int,
    samples: np.ndarray,
    raw_timestamps: np.ndarray,
    *,
    status: int = 0,
    timestamp_type: int = TimestampType.PTP,
    slot: int = 1,
    lidar_id: int = 1,
) -> np.ndarray:
    """Build datagrams of one data type: (n_packets, payload_size) uint8, one row per datagram.

    samples: (n_packets, info.samples) records of `DATA_TYPES[data_type].sample_dtype`.
    raw_timestamps: (n_packets,) uint64 as they go on the wire (see `ns_to_gps_stamp` for type 3).
    """
    info = DATA_TYPES[data_type]
    n = len(raw_timestamps)
    if samples.shape != (n, info.samples):
        raise PacketError(
            f"data type {data_type} needs samples of shape ({n}, {info.samples}), got {samples.shape}"
        )
    pk = np.zeros(n, packet_dtype(info))
    pk["version"] = PROTOCOL_VERSION
    pk["slot"] = slot
    pk["id"] = lidar_id
    pk["status"] = status
    pk["timestamp_type"] = timestamp_type
    pk["data_type"] = data_type
    pk["timestamp"] = raw_timestamps
    pk["samples"] = samples
    return pk.view(np.uint8).reshape(n, info.payload_size)


def cartesian_samples(
    data_type: int, xyz_m: np.ndarray, reflectivity: np.ndarray, tag: np.ndarray | None = None
) -> np.ndarray:
    """Pack points of a Cartesian data type (0, 2, 4, 7) into (n_packets, samples) records.

    xyz_m: (n_packets * samples * returns, 3) metres, rounded to mm; (0, 0, 0) for no return.
    """
    info = DATA_TYPES[data_type]
    if info.spherical or info.data_type == DataType.IMU:
        raise PacketError(f"data type {data_type} is not a Cartesian point type")
    per_packet = info.points_per_packet
    if len(xyz_m) % per_packet:
        raise PacketError(
            f"data type {data_type} packs {per_packet} points a packet, got {len(xyz_m)} points"
        )
    n = len(xyz_m) // per_packet
    mm = (
        np.round(np.asarray(xyz_m, np.float64) * 1000.0)
        .astype(np.int32)
        .reshape(n, info.samples, info.returns, 3)
    )
    out = np.zeros((n, info.samples), info.sample_dtype)
    target = out if info.returns == 1 else out["ret"]
    shape = (n, info.samples) if info.returns == 1 else (n, info.samples, info.returns)
    for i, c in enumerate("xyz"):
        target[c] = mm[..., i].reshape(shape)
    target["reflectivity"] = np.asarray(reflectivity, np.uint8).reshape(shape)
    if info.has_tag:
        target["tag"] = (
            np.zeros(len(xyz_m), np.uint8) if tag is None else np.asarray(tag, np.uint8)
        ).reshape(shape)
    return out


def spherical_samples(
    data_type: int, depth_m: np.ndarray, theta_deg: np.ndarray, phi_deg: np.ndarray,
    reflectivity: np.ndarray, tag: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """Pack points of a spherical data type (1, 3, 5, 8) into (n_packets, samples) records.

    depth_m, reflectivity, tag: (n_packets * samples * returns,); theta_deg (zenith) and phi_deg
    (azimuth): (n_packets * samples,), shared by the returns of a sample. Depth 0 means no return.
    """
    info = DATA_TYPES[data_type]
    if not info.spherical:
        raise PacketError(f"data type {data_type} is not a spherical point type")
    n = len(theta_deg) // info.samples
    if len(theta_deg) != n * info.samples or len(depth_m) != len(theta_deg) * info.returns:
        raise PacketError(
            f"data type {data_type} packs {info.samples} samples x {info.returns} returns a packet, "
            f"got {len(theta_deg)} angles and {len(depth_m)} depths"
        )
    out = np.zeros((n, info.samples), info.sample_dtype)
    out["theta"] = np.round(np.asarray(theta_deg) * 100).astype(np.uint16).reshape(n, info.samples)
    out["phi"] = np.round(np.mod(phi_deg, 360.0) * 100).astype(np.uint16).reshape(n, info.samples)
    target = out if info.returns == 1 else out["ret"]
    shape = (n, info.samples) if info.returns == 1 else (n, info.samples, info.returns)
    target["depth"] = (
        np.round(np.asarray(depth_m, np.float64) * 1000).astype(np.uint32).reshape(shape)
    )
    target["reflectivity"] = np.asarray(reflectivity, np.uint8).reshape(shape)
    if info.has_tag:
        target["tag"] = (
            np.zeros(len(depth_m), np.uint8) if tag is None else np.asarray(tag, np.uint8)
        ).reshape(shape)
    return out


def imu_samples(gyro: np.ndarray, acc: np.ndarray) -> np.ndarray:
    """Pack IMU readings (N, 3) rad/s and (N, 3) g into (N, 1) type-6 records."""
    out = np.zeros((len(gyro), 1), DATA_TYPES[6].sample_dtype)
    out["gyro"][:, 0] = gyro
    out["acc"][:, 0] = acc
    return out
