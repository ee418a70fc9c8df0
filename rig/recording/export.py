"""Export decoded points to PLY, LAS 1.4 and CSV, streaming.

Exports keep the real returns only (`LidarPoints.valid`), in the LiDAR frame, metres. Points
arrive chunk by chunk and are written as they come (PLY patches its vertex count at the end,
laspy updates the LAS header on close), so a long recording never sits in memory at once. Every
output is written under a temporary name and renamed at the end (`rig.files.OutputFile`).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from rig.errors import FormatError
from rig.files import OutputFile
from rig.livox import LidarPoints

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
