"""Shared byte-level builders for the tests: Livox SDK-1 packets of every data type, pcap and pcapng
files, LVX v1.0 / v1.1 files.

They lay bytes out from the format description (/work/shared/reference/livox.md) with `struct`
and their own numpy dtypes, independently of the code under test, so a reader is checked against
the documented layout rather than against our own writer. Other test files import from here:
the names below are a stable API.

Packets
  DATA_TYPE_LAYOUT[dt] -> (samples, returns, sample_size)   the documented table (section 1.2)
  make_packets(data_type, n_packets, *, seed, ...) -> Packets   datagrams + what decoding must give
  imu_packets(n, *, seed, start_ns, period_ns) -> Packets
  tele15_stream(n_point_packets, *, seed, start_ns, imu=True) -> Stream   points + IMU interleaved
  gps_stamp(year, month, day, hour, microsecond) -> int         a raw type-3 stamp
  header(data_type, raw_stamp, *, version, slot, lidar_id, status, timestamp_type) -> bytes

Link layer and captures
  udp_frame(payload, *, src, dst, link, vlan, ipv6, fragment, protocol) -> bytes
  pcap_record(ts_ns, frame, *, byte_order, nanosecond, caplen, origlen) -> bytes
  pcap_file(frames, *, byte_order, nanosecond, linktype, snaplen) -> bytes
  pcapng_file(frames, *, byte_order, linktype, tsresol, interfaces) -> bytes

LVX
  lvx_device(code, index, *, v10) -> bytes; lvx_file(frames, ...) -> bytes; lvx_v10_packet(...)
  frames_by_stamp(payloads, frame_ns) -> the 50 ms frame grouping an LVX writer must make

Real data
  REAL_CAPTURE, requires_real_capture, real_datagrams() (parsed with dpkt, as an oracle)
"""

from __future__ import annotations

import calendar
import ipaddress
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

REAL_CAPTURE = Path(__file__).resolve().parents[1].parent / "shared/data/livox_tele15_small.pcap"
requires_real_capture = pytest.mark.skipif(
    not REAL_CAPTURE.exists(), reason=f"real capture {REAL_CAPTURE} is absent"
)

PTP_T0 = 1_726_588_075_299_964_555  # the real capture's first point packet stamp
TELE15_STATUS = 0x40006840
TELE15_SPACING_NS = 399_360  # 96 x 4160 ns
IMU_PERIOD_NS = 5_000_000
LVX_MAGIC = 0xAC0EA767

# --- packets -------------------------------------------------------------------------------------

# data type -> (samples per packet, returns per sample, bytes per sample), livox.md section 1.2
DATA_TYPE_LAYOUT = {
    0: (100, 1, 13),
    1: (100, 1, 9),
    2: (96, 1, 14),
    3: (96, 1, 10),
    4: (48, 2, 28),
    5: (48, 2, 16),
    6: (1, 1, 24),
    7: (30, 3, 42),
    8: (30, 3, 22),
}
SPHERICAL = {1, 3, 5, 8}
HAS_TAG = {2, 3, 4, 5, 7, 8}
POINT_INTERVAL = {0: 10_000, 1: 10_000, 2: 4160, 3: 4160, 4: 4160, 5: 4160, 7: 4160, 8: 4160}

_HEADER = struct.Struct("<BBBBIBBQ")
assert _HEADER.size == 18


def payload_size(data_type: int) -> int:
    samples, _, size = DATA_TYPE_LAYOUT[data_type]
    return 18 + samples * size


def header(
    data_type: int,
    raw_stamp: int,
    *,
    version: int = 5,
    slot: int = 1,
    lidar_id: int = 1,
    status: int = TELE15_STATUS,
    timestamp_type: int = 1,
) -> bytes:
    """The 18-byte SDK-1 packet header."""
    return _HEADER.pack(version, slot, lidar_id, 0, status, timestamp_type, data_type, raw_stamp)


def gps_stamp(year: int, month: int, day: int, hour: int, microsecond: int) -> int:
    """A timestamp-type-3 stamp: bytes year-2000, month, day, hour, u32 us within the hour."""
    raw = struct.pack("<BBBBI", year - 2000, month, day, hour, microsecond)
    return struct.unpack("<Q", raw)[0]


def gps_ns(year: int, month: int, day: int, hour: int, microsecond: int) -> int:
    return calendar.timegm((year, month, day, hour, 0, 0)) * 1_000_000_000 + microsecond * 1000


# Per data type, the sample layout as a numpy dtype written from the table (not from rig.livox).
def _sample_dtype(dt: int) -> np.dtype:
    cart = [("x", "<i4"), ("y", "<i4"), ("z", "<i4"), ("refl", "u1")]
    sph_ret = [("depth", "<u4"), ("refl", "u1"), ("tag", "u1")]
    table = {
        0: cart,
        1: [("depth", "<u4"), ("theta", "<u2"), ("phi", "<u2"), ("refl", "u1")],
        2: [*cart, ("tag", "u1")],
        3: [("depth", "<u4"), ("theta", "<u2"), ("phi", "<u2"), ("refl", "u1"), ("tag", "u1")],
        4: [("r", [*cart, ("tag", "u1")], (2,))],
        5: [("theta", "<u2"), ("phi", "<u2"), ("r", sph_ret, (2,))],
        6: [("gyro", "<f4", (3,)), ("acc", "<f4", (3,))],
        7: [("r", [*cart, ("tag", "u1")], (3,))],
        8: [("theta", "<u2"), ("phi", "<u2"), ("r", sph_ret, (3,))],
    }
    out = np.dtype(table[dt])
    assert out.itemsize == DATA_TYPE_LAYOUT[dt][2]
    return out


@dataclass(frozen=True)
class Packets:
    """Datagrams of one data type and what decoding them must give.

    rows: (n, payload_size) uint8; stamps_ns: (n,) packet stamps in ns. Per point (in packet,
    sample, return order): xyz (N, 3) float64 metres, reflectivity, tag, return_index,
    timestamp_ns, valid. IMU: gyro (n, 3) rad/s, acc (n, 3) g.
    """

    data_type: int
    rows: np.ndarray
    stamps_ns: np.ndarray
    xyz: np.ndarray | None = None
    reflectivity: np.ndarray | None = None
    tag: np.ndarray | None = None
    return_index: np.ndarray | None = None
    timestamp_ns: np.ndarray | None = None
    valid: np.ndarray | None = None
    gyro: np.ndarray | None = None
    acc: np.ndarray | None = None

    def payloads(self) -> list[bytes]:
        return [r.tobytes() for r in self.rows]


def _headers(data_type, raw_stamps, *, version, slot, lidar_id, status, timestamp_type):
    h = np.zeros(len(raw_stamps), np.dtype("u1,u1,u1,u1,<u4,u1,u1,<u8"))
    h["f0"], h["f1"], h["f2"], h["f4"] = version, slot, lidar_id, status
    h["f5"], h["f6"], h["f7"] = timestamp_type, data_type, raw_stamps
    return h.view(np.uint8).reshape(len(raw_stamps), 18)


def make_packets(
    data_type: int,
    n_packets: int = 3,
    *,
    seed: int = 0,
    start_ns: int = PTP_T0,
    spacing_ns: int | None = None,
    timestamp_type: int = 1,
    raw_stamps: np.ndarray | None = None,
    status: int = TELE15_STATUS,
    slot: int = 1,
    lidar_id: int = 1,
    version: int = 5,
    zero_fraction: float = 0.05,
) -> Packets:
    """Random point packets (or IMU, data type 6) of one data type.

    Cartesian coordinates are whole mm in +-300 m; spherical depths up to 500 m with zenith 0-180
    and azimuth 0-360 deg in 0.01 deg; a `zero_fraction` of returns is a no-return slot (all-zero
    coordinates or depth 0). Stamps: start_ns + k * spacing (default: the data type's packet
    period), or `raw_stamps` as they go on the wire (with their ns in `stamps_ns` equal to them
    unless timestamp_type is 3, when the caller passes GPS stamps and gets their ns back).
    """
    if data_type == 6:
        return imu_packets(n_packets, seed=seed, start_ns=start_ns, timestamp_type=timestamp_type)
    rng = np.random.default_rng(seed)
    samples, returns, _ = DATA_TYPE_LAYOUT[data_type]
    interval = POINT_INTERVAL[data_type]
    if spacing_ns is None:
        spacing_ns = samples * interval
    if raw_stamps is None:
        stamps = start_ns + np.arange(n_packets, dtype=np.int64) * spacing_ns
        raw = stamps.astype(np.uint64)
    else:
        raw = np.asarray(raw_stamps, np.uint64)
        stamps = (
            np.array([_gps_raw_to_ns(int(r)) for r in raw], np.int64)
            if timestamp_type == 3
            else raw.astype(np.int64)
        )
    sd = _sample_dtype(data_type)
    s = np.zeros((n_packets, samples), sd)
    n_pts = n_packets * samples * returns
    refl = rng.integers(0, 256, n_pts, dtype=np.uint8)
    tag = rng.choice(np.array([0x10, 0x18, 0x11, 0x20, 0x30, 0x14], np.uint8), n_pts)
    zero = rng.random(n_pts) < zero_fraction
    shape = (n_packets, samples, returns)
    if data_type in SPHERICAL:
        depth = rng.integers(1, 500_000, n_pts).astype(np.uint32)
        depth[zero] = 0
        theta = rng.integers(0, 18001, n_packets * samples).astype(np.uint16)
        phi = rng.integers(0, 36000, n_packets * samples).astype(np.uint16)
        target = s if returns == 1 and data_type in (1, 3) else s["r"]
        sub = (n_packets, samples) if data_type in (1, 3) else shape
        target["depth"] = depth.reshape(sub)
        target["refl"] = refl.reshape(sub)
        if data_type in HAS_TAG:
            target["tag"] = tag.reshape(sub)
        s["theta"] = theta.reshape(n_packets, samples)
        s["phi"] = phi.reshape(n_packets, samples)
        th = np.radians(np.repeat(theta.astype(np.float64), returns) / 100)
        ph = np.radians(np.repeat(phi.astype(np.float64), returns) / 100)
        r = depth / 1000.0
        xyz = np.column_stack(
            [r * np.sin(th) * np.cos(ph), r * np.sin(th) * np.sin(ph), r * np.cos(th)]
        )
        valid = depth != 0
    else:
        mm = rng.integers(-300_000, 300_000, (n_pts, 3)).astype(np.int32)
        mm[zero] = 0
        target = s if data_type in (0, 2) else s["r"]
        sub = (n_packets, samples) if data_type in (0, 2) else shape
        for i, c in enumerate("xyz"):
            target[c] = mm[:, i].reshape(sub)
        target["refl"] = refl.reshape(sub)
        if data_type in HAS_TAG:
            target["tag"] = tag.reshape(sub)
        xyz = mm / 1000.0
        valid = (mm != 0).any(axis=1)
    if data_type not in HAS_TAG:
        tag = np.zeros(n_pts, np.uint8)
    hdr = _headers(
        data_type,
        raw,
        version=version,
        slot=slot,
        lidar_id=lidar_id,
        status=status,
        timestamp_type=timestamp_type,
    )
    rows = np.hstack([hdr, s.view(np.uint8).reshape(n_packets, -1)])
    t = stamps[:, None] + np.arange(samples, dtype=np.int64)[None, :] * interval
    return Packets(
        data_type,
        np.ascontiguousarray(rows),
        stamps,
        xyz,
        refl,
        tag,
        np.tile(np.arange(returns, dtype=np.uint8), n_packets * samples),
        np.repeat(t.reshape(-1), returns),
        valid,
    )


def _gps_raw_to_ns(raw: int) -> int:
    y, mo, d, h, us = struct.unpack("<BBBBI", struct.pack("<Q", raw))
    return gps_ns(2000 + y, mo, d, h, us)


def imu_packets(
    n: int,
    *,
    seed: int = 0,
    start_ns: int = PTP_T0 + 1_386_860,
    period_ns: int = IMU_PERIOD_NS,
    timestamp_type: int = 1,
) -> Packets:
    """Type-6 packets: gyro ~N(0, 0.002) rad/s, acc near (-0.073, -0.011, 0.992) g."""
    rng = np.random.default_rng(seed + 1000)
    stamps = start_ns + np.arange(n, dtype=np.int64) * period_ns
    gyro = rng.normal(0, 0.002, (n, 3)).astype(np.float32)
    acc = (np.array([-0.073, -0.011, 0.992]) + rng.normal(0, 0.001, (n, 3))).astype(np.float32)
    s = np.zeros((n, 1), _sample_dtype(6))
    s["gyro"][:, 0], s["acc"][:, 0] = gyro, acc
    hdr = _headers(
        6,
        stamps.astype(np.uint64),
        version=5,
        slot=1,
        lidar_id=1,
        status=TELE15_STATUS,
        timestamp_type=timestamp_type,
    )
    rows = np.ascontiguousarray(np.hstack([hdr, s.view(np.uint8).reshape(n, 24)]))
    return Packets(6, rows, stamps, gyro=gyro, acc=acc)


@dataclass(frozen=True)
class Stream:
    """A Tele-15 stream: point and IMU datagrams merged in stamp order.

    payloads[i] with stamps_ns[i]; is_imu[i]; points / imu: the two source `Packets`."""

    payloads: list[bytes]
    stamps_ns: np.ndarray
    is_imu: np.ndarray
    points: Packets
    imu: Packets


def tele15_stream(
    n_point_packets: int, *, seed: int = 0, start_ns: int = PTP_T0, imu: bool = True
) -> Stream:
    """Type-2 point packets every 399,360 ns, type-6 IMU every 5 ms, PTP stamps, like the real
    capture."""
    pts = make_packets(2, n_point_packets, seed=seed, start_ns=start_ns, zero_fraction=0.001)
    span = n_point_packets * TELE15_SPACING_NS
    n_imu = int(span // IMU_PERIOD_NS) if imu else 0
    imus = imu_packets(n_imu, seed=seed, start_ns=start_ns + 1_386_860)
    rows = [(int(t), 0, r.tobytes()) for t, r in zip(pts.stamps_ns, pts.rows)]
    rows += [(int(t), 1, r.tobytes()) for t, r in zip(imus.stamps_ns, imus.rows)]
    rows.sort(key=lambda x: (x[0], x[1]))
    return Stream(
        [r for _, _, r in rows],
        np.array([t for t, _, _ in rows], np.int64),
        np.array([k == 1 for _, k, _ in rows], bool),
        pts,
        imus,
    )


# --- link layer and captures ---------------------------------------------------------------------


def ip_checksum(header_bytes: bytes) -> int:
    total = sum(struct.unpack(f">{len(header_bytes) // 2}H", header_bytes))
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


def udp_frame(
    payload: bytes,
    *,
    src: tuple[str, int] = ("10.222.1.12", 60001),
    dst: tuple[str, int] = ("10.222.1.1", 56001),
    link: str = "ethernet",
    vlan: tuple[int, ...] = (),
    ipv6: bool = False,
    fragment: bool = False,
    protocol: int = 17,
    udp_length: int | None = None,
) -> bytes:
    """A UDP datagram in a frame of the given link type: "ethernet" (with `vlan` tags), "sll",
    "sll2", "raw" (bare IP), "null" (BSD loopback). udp_length overrides the UDP length field."""
    udp = struct.pack(">HHHH", src[1], dst[1], udp_length or 8 + len(payload), 0) + payload
    if ipv6:
        ip = (
            struct.pack(">IHBB", 6 << 28, len(udp), 44 if fragment else protocol, 64)
            + ipaddress.IPv6Address("fd00::12").packed
            + ipaddress.IPv6Address("fd00::1").packed
        )
        if fragment:
            ip += struct.pack(">BBHI", protocol, 0, 0x0001, 7)
        ethertype = 0x86DD
    else:
        flags = 0x2000 if fragment else 0x4000
        fields = [0x45, 0, 20 + len(udp), 1, flags, 64, protocol, 0]
        raw = struct.pack(">BBHHHBBH", *fields)
        raw += ipaddress.IPv4Address(src[0]).packed + ipaddress.IPv4Address(dst[0]).packed
        fields[-1] = ip_checksum(raw)
        ip = struct.pack(">BBHHHBBH", *fields) + raw[12:]
        ethertype = 0x0800
    packet = ip + udp
    if link == "ethernet":
        tags = b""
        inner = ethertype
        for i, vid in enumerate(vlan):
            tpid = 0x88A8 if (i == 0 and len(vlan) > 1) else 0x8100
            tags += struct.pack(">HH", tpid, vid)
        head = bytes.fromhex("020000000001 020000000002")
        if vlan:
            # The outer TPID replaces the EtherType; the inner EtherType follows the last tag.
            return head + tags + struct.pack(">H", inner) + packet
        return head + struct.pack(">H", inner) + packet
    if link == "sll":
        return struct.pack(">HHH8sH", 0, 1, 6, bytes(8), ethertype) + packet
    if link == "sll2":
        return struct.pack(">HHIHBB8s", ethertype, 0, 2, 1, 0, 6, bytes(8)) + packet
    if link == "raw":
        return packet
    if link == "null":
        return struct.pack("<I", 24 if ipv6 else 2) + packet
    raise ValueError(link)


LINKTYPES = {"ethernet": 1, "sll": 113, "sll2": 276, "raw": 101, "null": 0}


def pcap_record(
    ts_ns: int,
    frame: bytes,
    *,
    byte_order: str = "<",
    nanosecond: bool = True,
    caplen: int | None = None,
    origlen: int | None = None,
) -> bytes:
    """One libpcap record: 16-byte header + captured bytes (frame[:caplen])."""
    sec, frac = divmod(ts_ns, 1_000_000_000)
    if not nanosecond:
        frac //= 1000
    caplen = len(frame) if caplen is None else caplen
    origlen = len(frame) if origlen is None else origlen
    return struct.pack(byte_order + "IIII", sec, frac, caplen, origlen) + frame[:caplen]


def pcap_file(
    frames: list[tuple[int, bytes]],
    *,
    byte_order: str = "<",
    nanosecond: bool = True,
    linktype: int = 1,
    snaplen: int = 65535,
) -> bytes:
    """A libpcap file of (capture ns, frame) records."""
    magic = 0xA1B23C4D if nanosecond else 0xA1B2C3D4
    out = struct.pack(byte_order + "IHHiIII", magic, 2, 4, 0, 0, snaplen, linktype)
    for ts, frame in frames:
        out += pcap_record(ts, frame, byte_order=byte_order, nanosecond=nanosecond)
    return out


def _pad4(b: bytes) -> bytes:
    return b + bytes(-len(b) % 4)


def _block(bo: str, btype: int, body: bytes) -> bytes:
    body = _pad4(body)
    n = 12 + len(body)
    return struct.pack(bo + "II", btype, n) + body + struct.pack(bo + "I", n)


def pcapng_file(
    frames: list[tuple[int, bytes]],
    *,
    byte_order: str = "<",
    linktype: int = 1,
    tsresol: int | None = 9,
    interfaces: list[tuple[int, int | None]] | None = None,
    frame_interfaces: list[int] | None = None,
) -> bytes:
    """A pcapng file: section header, interface blocks ((linktype, tsresol) each; default one of
    `linktype`), then one enhanced packet block per (capture ns, frame)."""
    bo = byte_order
    out = _block(bo, 0x0A0D0D0A, struct.pack(bo + "IHHq", 0x1A2B3C4D, 1, 0, -1))
    interfaces = interfaces or [(linktype, tsresol)]
    for link, resol in interfaces:
        opts = b""
        if resol is not None:
            opts += struct.pack(bo + "HH", 9, 1) + _pad4(bytes([resol]))
        opts += struct.pack(bo + "HH", 0, 0)
        out += _block(bo, 1, struct.pack(bo + "HHI", link, 0, 262144) + opts)
    for k, (ts, frame) in enumerate(frames):
        iface = frame_interfaces[k] if frame_interfaces else 0
        resol = interfaces[iface][1]
        units = 10**resol if resol is not None else 10**6
        t = ts * units // 1_000_000_000
        body = struct.pack(bo + "IIIII", iface, t >> 32, t & 0xFFFFFFFF, len(frame), len(frame))
        out += _block(bo, 6, body + frame)
    return out


# --- LVX -----------------------------------------------------------------------------------------


def lvx_device(code: str = "0TFDFCE00502151", index: int = 0, *, v10: bool = False) -> bytes:
    """A device info block: 59 bytes (v1.1), or 58 without extrinsic_enable (v1.0)."""
    pose = struct.pack("<6f", 0.5, -1.0, 2.0, 0.1, 0.2, 0.3)
    head = code.encode().ljust(16, b"\0") + bytes(16) + bytes([index, 2])
    return head + pose if v10 else head + b"\x01" + pose


def lvx_file(
    frames: list[list[tuple[int, bytes]]],
    *,
    devices: int = 1,
    version: tuple[int, int, int, int] = (1, 1, 0, 0),
    magic: int = LVX_MAGIC,
    signature: bytes = b"livox_tech",
    frame_duration_ms: int = 50,
) -> bytes:
    """An LVX file of frames of (device_index, datagram) packages, absolute offsets, index from 0.
    version (1, 0, ...) writes the v1.0 layout (1-byte private header, 58-byte devices, 32-byte
    frame headers with a packet count)."""
    v10 = version[1] == 0
    out = signature.ljust(16, b"\0") + bytes(version) + struct.pack("<I", magic)
    out += bytes([devices]) if v10 else struct.pack("<IB", frame_duration_ms, devices)
    out += b"".join(lvx_device(f"SN{i:013d}", i, v10=v10) for i in range(devices))
    for index, packages in enumerate(frames):
        body = b"".join(bytes([dev]) + payload for dev, payload in packages)
        fh = 32 if v10 else 24
        cur = len(out)
        nxt = cur + fh + len(body)
        if v10:
            out += struct.pack("<QQQQ", cur, nxt, index, len(packages))
        else:
            out += struct.pack("<QQQ", cur, nxt, index)
        out += body
    return out


def lvx_v10_packet(
    xyz_m: np.ndarray,
    reflectivity: np.ndarray,
    raw_stamp: int,
    *,
    data_type: int = 0,
    timestamp_type: int = 1,
) -> bytes:
    """A v1.0 packet (without the device byte): header + 100 x (f32 x, y, z m, u8 refl)."""
    pts = np.zeros(100, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1")]))
    pts["x"], pts["y"], pts["z"] = (np.asarray(xyz_m, np.float32)[:, i] for i in range(3))
    pts["r"] = reflectivity
    return header(data_type, raw_stamp, timestamp_type=timestamp_type) + pts.tobytes()


def frames_by_stamp(stamps_ns: np.ndarray, frame_ns: int = 50_000_000) -> list[list[int]]:
    """Indices per frame for packets in order: a frame covers [start, start + frame_ns) on a grid
    from the first stamp (stamps here never run backwards by more than a frame)."""
    frames: list[list[int]] = []
    start = None
    for i, t in enumerate(np.asarray(stamps_ns).tolist()):
        if start is None or t >= start + frame_ns:
            start = t if start is None else start + (t - start) // frame_ns * frame_ns
            frames.append([])
        frames[-1].append(i)
    return frames


# --- real data -----------------------------------------------------------------------------------


def real_datagrams() -> list[tuple[int, int, int, bytes]]:
    """(capture ns, UDP source port, destination port, payload) of every frame of the real capture,
    parsed with dpkt's Ethernet/IP/UDP classes: an oracle independent of rig.recording.PcapReader."""
    import dpkt

    out = []
    with open(REAL_CAPTURE, "rb") as f:
        for ts, frame in dpkt.pcap.Reader(f):
            eth = dpkt.ethernet.Ethernet(frame)
            udp = eth.data.data
            out.append((round(float(ts) * 1e6) * 1000, udp.sport, udp.dport, bytes(udp.data)))
    return out


def write(tmp_path: Path, name: str, data: bytes) -> Path:
    """Write bytes to tmp_path / name and return the path."""
    path = tmp_path / name
    path.write_bytes(data)
    return path


# --- small disks -----------------------------------------------------------------------------


class SmallDisk:
    """A tmpfs of `size` bytes mounted at `path` (root and CAP_SYS_ADMIN needed): a full disk
    on demand. `resize` remounts it (its files stay); `read_only` remounts it read-only."""

    def __init__(self, path: Path, size: int) -> None:
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        self._mount(["-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)])

    def _mount(self, args: list[str]) -> None:
        import subprocess

        done = subprocess.run(["mount", *args], capture_output=True, text=True)
        if done.returncode != 0:
            raise OSError(done.stderr.strip() or f"mount exited with {done.returncode}")

    def resize(self, size: int) -> None:
        self._mount(["-o", f"remount,size={size}", str(self.path)])

    def read_only(self) -> None:
        self._mount(["-o", "remount,ro", str(self.path)])

    def unmount(self) -> None:
        import subprocess

        subprocess.run(["umount", "-l", str(self.path)], capture_output=True)


@pytest.fixture
def small_disk(tmp_path):
    """A 64 KiB tmpfs under tmp_path (`SmallDisk`); the test is skipped, with the reason, where
    this machine does not let the tests mount one (not root, a container without the right)."""
    try:
        disk = SmallDisk(tmp_path / "disk", 64 * 1024)
    except OSError as err:
        pytest.skip(f"cannot mount a tmpfs for a full-disk test: {err}")
    try:
        yield disk
    finally:
        disk.unmount()
