"""Export decoded points to PLY, LAS 1.4 and CSV, and convert recordings between pcap and LVX.

Exports keep the real returns only (`LidarPoints.valid`), in the LiDAR frame, metres. They stream:
points arrive chunk by chunk and are written as they come (PLY patches its vertex count at the
end, laspy updates the LAS header on close), so a long recording never sits in memory at once.
Every output is written under a temporary name and renamed at the end (`OutputFile`).

Conversion (`convert_recording`) copies the Livox datagrams bit for bit and in order: pcap(ng) ->
LVX v1.1 -> pcap gives back the same payloads. LVX has no capture times; going to pcap, a packet's
own stamp is its capture time when it looks like Unix time (PTP or GPS stamps between 2000 and
2100), else the input file's modification time plus the stamp's offset from the first such stamp.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rig.errors import FormatError
from rig.files import OutputFile
from rig.livox import LidarPoints, TimestampType, decode_datagrams
from rig.recording import Recording, open_recording

# --- PLY -----------------------------------------------------------------------------------------

PLY_VERTEX = np.dtype(
    [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("reflectivity", "u1"),
        ("tag", "u1"),
        ("return_index", "u1"),
        ("timestamp", "<f8"),
    ]
)
_COUNT_WIDTH = 12  # digits reserved for the vertex count, patched when the file is complete


def _ply_header(count: int) -> bytes:
    return (
        "ply\n"
        "format binary_little_endian 1.0\n"
        "comment lead-toolkit: Livox returns, LiDAR frame, metres; timestamp in seconds\n"
        f"element vertex {count:0{_COUNT_WIDTH}d}\n"
        "property float x\n"
        "property float y\n"
        "property float z\n"
        "property uchar reflectivity\n"
        "property uchar tag\n"
        "property uchar return_index\n"
        "property double timestamp\n"
        "end_header\n"
    ).encode("ascii")


def _valid(points: LidarPoints) -> LidarPoints:
    return points if points.valid.all() else points.select(points.valid)


def write_ply(path: str | os.PathLike, chunks: Iterable[LidarPoints]) -> int:
    """Binary little-endian PLY of the real returns: x y z float (m), reflectivity, tag and
    return_index uchar, timestamp double (seconds on the sensor's clock; ~0.24 us resolution for
    Unix times). Returns the number of points written."""
    count = 0
    with OutputFile(path) as out:
        header = _ply_header(0)
        out.file.write(header)
        for chunk in chunks:
            pts = _valid(chunk)
            rec = np.empty(len(pts), PLY_VERTEX)
            rec["x"], rec["y"], rec["z"] = pts.xyz[:, 0], pts.xyz[:, 1], pts.xyz[:, 2]
            rec["reflectivity"] = pts.reflectivity
            rec["tag"] = pts.tag
            rec["return_index"] = pts.return_index
            rec["timestamp"] = pts.timestamp_ns * 1e-9
            out.file.write(rec.tobytes())
            count += len(pts)
        out.file.seek(0)
        out.file.write(_ply_header(count))
    return count


def read_ply(path: str | os.PathLike) -> np.ndarray:
    """Read back a PLY written by `write_ply`: a (N,) `PLY_VERTEX` array."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise FormatError("expected a PLY file starting with 'ply' and an 'end_header' line", 0)
    header = data[:end].decode("ascii", "replace").splitlines()
    counts = [int(line.split()[2]) for line in header if line.startswith("element vertex")]
    if not counts:
        raise FormatError("PLY header has no 'element vertex' line", 0)
    body = data[end + len(b"end_header\n") :]
    if len(body) != counts[0] * PLY_VERTEX.itemsize:
        raise FormatError(
            f"PLY body holds {len(body)} bytes, expected {counts[0]} x {PLY_VERTEX.itemsize}",
            end,
        )
    return np.frombuffer(body, PLY_VERTEX)


# --- LAS -----------------------------------------------------------------------------------------

LAS_SCALE = 0.001  # mm, the Livox resolution


def write_las(path: str | os.PathLike, chunks: Iterable[LidarPoints]) -> int:
    """LAS 1.4, point format 6, of the real returns.

    x, y, z: metres at mm scale; intensity: reflectivity x 257 (0-255 spread over 16 bits, as the
    LAS spec asks); gps_time: seconds on the sensor's clock (Unix time for PTP/GPS stamps, no leap
    second conversion); return_number: return_index + 1; number_of_returns: the most returns seen
    in the chunk. Extra bytes keep the raw `reflectivity` and Livox `tag`. Returns the count.
    """
    import laspy

    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([LAS_SCALE] * 3)
    header.offsets = np.zeros(3)
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams("reflectivity", np.uint8, "Livox reflectivity 0-255"),
            laspy.ExtraBytesParams("tag", np.uint8, "Livox tag byte"),
        ]
    )
    count = 0
    with (
        OutputFile(path) as out,
        laspy.open(out.file, mode="w", header=header, closefd=False) as writer,
    ):
        for chunk in chunks:
            pts = _valid(chunk)
            if not len(pts):
                continue
            rec = laspy.ScaleAwarePointRecord.zeros(len(pts), header=header)
            rec.x, rec.y, rec.z = (pts.xyz[:, i].astype(np.float64) for i in range(3))
            rec.intensity = pts.reflectivity.astype(np.uint16) * 257
            rec.gps_time = pts.timestamp_ns * 1e-9
            rec.return_number = pts.return_index.astype(np.uint8) + 1
            rec.number_of_returns = np.full(len(pts), int(pts.return_index.max()) + 1, np.uint8)
            rec.reflectivity = pts.reflectivity
            rec.tag = pts.tag
            writer.write_points(rec)
            count += len(pts)
    return count


# --- CSV -----------------------------------------------------------------------------------------

CSV_COLUMNS = ("x", "y", "z", "reflectivity", "tag", "return_index", "timestamp_ns")
_CSV_ROW = "%.3f,%.3f,%.3f,%d,%d,%d,%d"


def write_csv(path: str | os.PathLike, chunks: Iterable[LidarPoints]) -> int:
    """CSV of the real returns with a header row: x,y,z (m, mm precision), reflectivity, tag,
    return_index, timestamp_ns. Returns the number of points written."""
    count = 0
    with OutputFile(path) as out:
        out.file.write((",".join(CSV_COLUMNS) + "\n").encode())
        for chunk in chunks:
            pts = _valid(chunk)
            if not len(pts):
                continue
            cols = (
                pts.xyz[:, 0].tolist(),
                pts.xyz[:, 1].tolist(),
                pts.xyz[:, 2].tolist(),
                pts.reflectivity.tolist(),
                pts.tag.tolist(),
                pts.return_index.tolist(),
                pts.timestamp_ns.tolist(),
            )
            text = "\n".join(map(_CSV_ROW.__mod__, zip(*cols))) + "\n"
            out.file.write(text.encode())
            count += len(pts)
    return count


EXPORTERS: dict[str, Callable[[str | os.PathLike, Iterable[LidarPoints]], int]] = {
    ".ply": write_ply,
    ".las": write_las,
    ".csv": write_csv,
}


# --- conversion ----------------------------------------------------------------------------------

_UNIX_2000_NS = 946_684_800 * 1_000_000_000
_UNIX_2100_NS = 4_102_444_800 * 1_000_000_000
_LIDAR_IP = 0xC0A80164  # 192.168.1.100 (+ device index) for LVX -> pcap
_HOST = ("192.168.1.50", 56001)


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
    kind: str  # "pcap", "lvx", ".ply", ".las", ".csv"
    datagrams: int = 0
    points: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    bad: dict[str, int] = field(default_factory=dict)


def _kept(offsets: np.ndarray, good_offsets: np.ndarray) -> np.ndarray:
    return np.isin(offsets, good_offsets)


def datagram_runs(rec: Recording, sources: list[int] | None = None) -> Iterator[DatagramRun]:
    """The recording's valid datagrams, chunk by chunk (bad ones raise or are counted in
    `rec.stats`, per the recording's strict flag). pcap devices: one per source IPv4 address,
    numbered in the order of `sources`, then of first appearance."""
    reader = rec.reader
    stats = rec.begin_pass()
    if rec.format == "lvx":
        for block in reader.blocks():
            batch = reader.decode_block(block)
            stats.add_bad(batch.bad)
            keep = _kept(block.offsets + block.base_offset, batch.packets["offset"])
            yield DatagramRun(
                block.buf,
                block.offsets[keep],
                block.lengths[keep],
                batch.packets["timestamp_ns"],
                batch.packets["timestamp_type"],
                batch.packets["data_type"],
                block.device_index[keep].astype(np.int64),
            )
    else:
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
            keep = _kept(chunk.offsets + chunk.base_offset, batch.packets["offset"])
            ips = chunk.src_ip[keep]
            _, first = np.unique(ips, return_index=True)
            for ip in ips[np.sort(first)].tolist():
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
    rec.end_pass(stats)


def _lookup(table: dict[int, int], keys: np.ndarray) -> np.ndarray:
    """table[k] for each key, vectorised."""
    if not len(keys):
        return np.zeros(0, np.int64)
    ks = np.array(list(table), np.int64)
    vs = np.array(list(table.values()), np.int64)
    order = np.argsort(ks)
    return vs[order][np.searchsorted(ks[order], keys.astype(np.int64))]


def _pcap_sources(rec: Recording) -> list[int]:
    """Source IPv4 addresses of the Livox datagrams, in order of first appearance (a cheap pass
    without decoding, so the LVX header can list the devices before the frames)."""
    seen: dict[int, None] = {}
    for chunk in rec.reader.datagram_chunks():
        _, first = np.unique(chunk.src_ip, return_index=True)
        for ip in chunk.src_ip[np.sort(first)].tolist():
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
    progress: Callable[[int], None] | None = None,
) -> ConvertResult:
    """Convert a pcap / pcapng / LVX recording by `output`'s suffix: .pcap (libpcap, ns), .lvx
    (v1.1), or a point export (.ply, .las, .csv). progress(bytes_done) is called per chunk."""
    from rig.lvx import LvxDevice, LvxWriter
    from rig.pcap import LIVOX_IMU_SOURCE_PORT, LIVOX_POINT_SOURCE_PORT, PcapWriter

    output = Path(output)
    suffix = output.suffix.lower()
    targets = (".pcap", ".lvx", *EXPORTERS)
    if suffix not in targets:
        raise FormatError(f"expected an output ending in {', '.join(targets)}, got {output.name!r}")
    if output.exists() and output.resolve() == Path(source).resolve():
        # The output replaces its target only at the end, but it would still replace the input.
        raise FormatError(f"the output {output} is the input file; give another name")
    with open_recording(source, port=port, strict=strict) as rec:
        result = ConvertResult(output, suffix.lstrip("."))
        if suffix in EXPORTERS:

            def points() -> Iterator[LidarPoints]:
                for batch in rec.chunks():
                    if progress is not None and len(batch.packets):
                        progress(int(batch.packets["offset"][-1]))
                    yield batch.points

            result.points = EXPORTERS[suffix](output, points())
        elif suffix == ".lvx":
            sources = None
            if rec.format == "lvx":
                devices = list(rec.devices)
            else:
                sources = _pcap_sources(rec)
                if len(sources) > 255:
                    raise FormatError(
                        f"an LVX file holds at most 255 devices, the capture has Livox data from "
                        f"{len(sources)} source addresses"
                    )
                devices = [LvxDevice(device_index=i) for i in range(max(1, len(sources)))]
            with LvxWriter(output, devices, int(getattr(rec.reader, "frame_duration_ms", 50))) as w:
                for run in datagram_runs(rec, sources):
                    if len(run.offsets):
                        w.write_datagrams(run.buf, run.offsets, run.lengths, run.device)
                        result.datagrams += len(run.offsets)
                        if progress is not None:
                            progress(result.datagrams)
        else:
            clock = _CaptureClock(int(Path(source).stat().st_mtime_ns))
            with PcapWriter(output) as w:
                for run in datagram_runs(rec):
                    if not len(run.offsets):
                        continue
                    if run.capture_ns is not None:
                        capture, ips, ports = run.capture_ns, run.src_ip, run.src_port
                    else:
                        capture = clock(run.stamps_ns, run.timestamp_type)
                        ips = (_LIDAR_IP + run.device).astype(np.uint32)
                        ports = np.where(
                            run.data_type == 6, LIVOX_IMU_SOURCE_PORT, LIVOX_POINT_SOURCE_PORT
                        )
                    w.write_datagrams(
                        run.buf,
                        run.offsets,
                        run.lengths,
                        capture,
                        dst=_HOST,
                        src_ips=ips,
                        src_ports=ports,
                    )
                    result.datagrams += len(run.offsets)
                    if progress is not None:
                        progress(result.datagrams)
        result.skipped = dict(rec.stats.skipped)
        result.bad = dict(rec.stats.bad)
    return result
