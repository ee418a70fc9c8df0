"""Terrestrial laser scans (the Riegl VZ-2000's exports): one reader per file format.

`read_tls(path)` picks the reader by suffix from `READERS` and returns a `TlsScan`: the points
in the scanner's own frame (`tls`, see `rig.geometry`), metres, float64 (TLS projects are often
geo-referenced with 6-7 digit coordinates, which float32 would round to centimetres).

Formats: LAS and LAZ (laspy with the lazrs backend), E57 (pye57), PLY and PCD (header and
payload decoded here with numpy; compressed PCD through Open3D), PTX and ASCII XYZ (hand
parsers). Open3D's own PLY/PCD readers return a silently wrong cloud on truncated or garbled
files (they only log a warning), which is why they are not trusted with the plain encodings.
Any unreadable file raises `ScanFormatError` with a one-line message.
"""

from __future__ import annotations

import io
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataset.errors import ScanFormatError

_INTENSITY_NAMES = ("intensity", "scalar_intensity", "reflectance", "scalar_reflectance",
                    "amplitude", "scalar_amplitude")  # fmt: skip


@dataclass(frozen=True)
class TlsScan:
    """One terrestrial scan.

    points: (N, 3) float64, metres, scanner frame (`tls`), no-returns removed.
    intensity: (N,) float32 in the file's own unit (Riegl reflectance is in dB and may be
        negative), or None when the file has none.
    pose: (4, 4) float64 `T_project_scanner` registration stored in the file (PTX, E57), or None.
        It is reported, not applied: calibration aligns the points as given here.
    """

    points: np.ndarray
    intensity: np.ndarray | None
    path: Path
    format: str
    pose: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


def read_tls(path: str | Path, *, scan_index: int = 0) -> TlsScan:
    """Read a terrestrial scan, format chosen by suffix (`READERS`).

    scan_index: which scan of a multi-scan file (E57, PTX) to read.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    reader = READERS.get(suffix)
    if reader is None:
        known = ", ".join(sorted(READERS))
        raise ScanFormatError(
            f"{path}: unknown scan format {path.suffix!r} (expected one of {known})"
        )
    if not path.is_file():
        raise ScanFormatError(f"{path}: no such scan file")
    if path.stat().st_size == 0:
        raise ScanFormatError(f"{path}: empty file")
    scan = reader(path, scan_index)
    return _checked(scan)


def _checked(scan: TlsScan) -> TlsScan:
    """Drop non-finite points and refuse a scan with no point left."""
    finite = np.isfinite(scan.points).all(axis=1)
    if not finite.all():
        intensity = None if scan.intensity is None else scan.intensity[finite]
        scan = TlsScan(scan.points[finite], intensity, scan.path, scan.format, scan.pose)
    if len(scan) == 0:
        raise ScanFormatError(f"{scan.path}: the scan holds no valid point")
    return scan


def _scan(points, intensity, path: Path, fmt: str, pose=None) -> TlsScan:
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if intensity is not None:
        intensity = np.ascontiguousarray(intensity, dtype=np.float32).reshape(-1)
    return TlsScan(points, intensity, path, fmt, pose)


# --- LAS / LAZ ------------------------------------------------------------------------------


def _read_las(path: Path, scan_index: int) -> TlsScan:
    import laspy

    _single_scan(path, scan_index)
    # Read in chunks: laspy.read allocates the header's point count up front, which a damaged
    # or hostile header sets to anything; chunks grow with the points the file really holds.
    xyz, intensity = [], []
    try:
        with laspy.open(path) as las:
            declared, size = las.header.point_count, las.header.point_format.size
            data_bytes = path.stat().st_size - las.header.offset_to_point_data
            if path.suffix.lower() == ".las" and declared * size > data_bytes:
                raise ScanFormatError(
                    f"{path}: header announces {declared:,} points of {size} bytes, the file "
                    f"holds {max(data_bytes, 0):,} bytes of points"
                )
            for chunk in las.chunk_iterator(_LAS_CHUNK):
                xyz.append(np.stack([chunk.x, chunk.y, chunk.z], axis=1))
                intensity.append(np.asarray(chunk.intensity))
    except ScanFormatError:
        raise
    except Exception as err:  # laspy/lazrs raise ValueError, LaspyException, LazrsError...
        raise ScanFormatError(f"{path}: not a readable LAS/LAZ file ({_one_line(err)})") from None
    got = sum(len(c) for c in xyz)
    if got != declared:
        raise ScanFormatError(f"{path}: header announces {declared} points, file holds {got}")
    fmt = "laz" if path.suffix.lower() == ".laz" else "las"
    points = np.concatenate(xyz) if xyz else np.empty((0, 3))
    return _scan(points, np.concatenate(intensity) if intensity else None, path, fmt)


_LAS_CHUNK = 2_000_000  # points per read


# --- E57 ------------------------------------------------------------------------------------


def _read_e57(path: Path, scan_index: int) -> TlsScan:
    try:
        import pye57
    except ImportError:  # pragma: no cover - pye57 is a declared dependency
        raise ScanFormatError(f"{path}: reading E57 needs the pye57 package") from None
    try:
        e57 = pye57.E57(str(path))
        count = e57.scan_count
        if not 0 <= scan_index < count:
            raise ScanFormatError(f"{path}: asked for scan {scan_index}, the file holds {count}")
        header = e57.get_header(scan_index)
        data = e57.read_scan(
            scan_index, intensity=True, transform=False, ignore_missing_fields=True
        )
        pose = _e57_pose(header) if header.has_pose() else None
    except ScanFormatError:
        raise
    except Exception as err:  # libE57Format raises E57Exception/RuntimeError/ValueError
        raise ScanFormatError(f"{path}: not a readable E57 file ({_one_line(err)})") from None
    if "cartesianX" in data:
        xyz = np.stack([data["cartesianX"], data["cartesianY"], data["cartesianZ"]], axis=1)
    elif "sphericalRange" in data:
        xyz = _spherical_to_cartesian(
            data["sphericalRange"], data["sphericalAzimuth"], data["sphericalElevation"]
        )
    else:
        raise ScanFormatError(
            f"{path}: E57 scan {scan_index} has neither cartesian nor spherical points"
        )
    return _scan(xyz, data.get("intensity"), path, "e57", pose)


def _e57_pose(header) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(header.rotation_matrix, dtype=np.float64)
    T[:3, 3] = np.asarray(header.translation, dtype=np.float64)
    return T


def _spherical_to_cartesian(r, azimuth, elevation) -> np.ndarray:
    """E57 spherical (range m, azimuth and elevation rad) -> (N, 3) cartesian."""
    r, az, el = (np.asarray(a, dtype=np.float64) for a in (r, azimuth, elevation))
    return np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)


# --- PLY ------------------------------------------------------------------------------------

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}  # byte order


@dataclass(frozen=True)
class _PlyHeader:
    encoding: str
    count: int
    properties: tuple[tuple[str, str], ...]  # (name, numpy type) of the vertex element
    vertex_first: bool
    size: int  # header bytes, up to and including the end_header line


def _ply_header(path: Path, data: bytes) -> _PlyHeader:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ScanFormatError(f"{path}: not a PLY file (no 'ply' magic / end_header)")
    size = data.find(b"\n", end) + 1
    if size == 0:
        raise ScanFormatError(f"{path}: PLY header is not terminated by a newline")
    encoding, count, props, elements, current = None, None, [], [], None
    for line in data[:size].decode("ascii", errors="replace").splitlines()[1:]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info", "end_header"):
            continue
        if words[0] == "format" and len(words) >= 2:
            encoding = words[1]
        elif words[0] == "element" and len(words) == 3:
            current = words[1]
            elements.append(current)
            if current == "vertex":
                count = _int_or_fail(path, words[2], "PLY vertex count")
        elif words[0] == "property" and current == "vertex":
            if len(words) != 3 or words[1] not in _PLY_TYPES:
                raise ScanFormatError(f"{path}: unsupported PLY vertex property {line.strip()!r}")
            props.append((words[2].lower(), _PLY_TYPES[words[1]]))
        elif words[0] not in ("property",):
            raise ScanFormatError(f"{path}: unexpected PLY header line {line.strip()!r}")
    if encoding not in _PLY_FORMATS:
        raise ScanFormatError(f"{path}: unknown PLY format {encoding!r}")
    if count is None or not {"x", "y", "z"} <= {name for name, _ in props}:
        raise ScanFormatError(f"{path}: PLY has no vertex element with x, y, z")
    return _PlyHeader(encoding, count, tuple(props), elements[0] == "vertex", size)


def _read_ply(path: Path, scan_index: int) -> TlsScan:
    _single_scan(path, scan_index)
    data = path.read_bytes()
    header = _ply_header(path, data)
    names = [name for name, _ in header.properties]
    if not header.vertex_first:
        raise ScanFormatError(f"{path}: PLY whose first element is not 'vertex'")
    if header.encoding == "ascii":
        table = _parse_table(path, data[header.size :], len(names), header.count, " ")
        columns = {name: table[:, i] for i, name in enumerate(names)}
    else:
        order = _PLY_FORMATS[header.encoding]
        dtype = np.dtype([(name, order + t) for name, t in header.properties])
        need = header.count * dtype.itemsize
        if len(data) - header.size < need:
            raise ScanFormatError(
                f"{path}: truncated PLY: {header.count} vertices need {need} bytes, "
                f"found {len(data) - header.size}"
            )
        table = np.frombuffer(data, dtype=dtype, count=header.count, offset=header.size)
        columns = {name: table[name] for name in names}
    xyz = np.stack([columns["x"], columns["y"], columns["z"]], axis=1)
    return _scan(xyz, _intensity_of(columns), path, "ply")


# --- PCD ------------------------------------------------------------------------------------

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip


def _pcd_header(path: Path, data: bytes) -> tuple[dict[str, list[str]], int]:
    fields: dict[str, list[str]] = {}
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            break
        line = data[pos:nl].decode("ascii", errors="replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        fields[key.upper()] = values
        if key.upper() == "DATA":
            return fields, pos
    raise ScanFormatError(f"{path}: not a PCD file (no DATA line in the header)")


def _read_pcd(path: Path, scan_index: int) -> TlsScan:
    _single_scan(path, scan_index)
    data = path.read_bytes()
    fields, start = _pcd_header(path, data)
    try:
        names = [n.lower() for n in fields["FIELDS"]]
        sizes = [int(v) for v in fields["SIZE"]]
        types = fields["TYPE"]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(names))]
        count = int(fields["POINTS"][0])
        encoding = fields["DATA"][0].lower()
    except (KeyError, IndexError, ValueError):
        raise ScanFormatError(f"{path}: PCD header lacks FIELDS/SIZE/TYPE/POINTS/DATA") from None
    if not {"x", "y", "z"} <= set(names) or not len(names) == len(sizes) == len(types) == len(
        counts
    ):
        raise ScanFormatError(f"{path}: PCD header fields are inconsistent or lack x, y, z")
    if encoding == "binary_compressed":
        return _read_pcd_open3d(path, count)
    try:
        dtype = np.dtype(
            [(n, _PCD_TYPES[(t, s)], (c,)) for n, s, t, c in zip(names, sizes, types, counts)]
        )
    except KeyError:
        raise ScanFormatError(f"{path}: unsupported PCD field type in {types}/{sizes}") from None
    if encoding == "ascii":
        table = _parse_table(path, data[start:], sum(counts), count, " ")
        offsets = np.cumsum([0, *counts])
        columns = {n: table[:, offsets[i]] for i, n in enumerate(names)}
    elif encoding == "binary":
        need = count * dtype.itemsize
        if len(data) - start < need:
            raise ScanFormatError(
                f"{path}: truncated PCD: {count} points need {need} bytes, found {len(data) - start}"
            )
        table = np.frombuffer(data, dtype=dtype, count=count, offset=start)
        columns = {n: table[n][:, 0] for n in names}
    else:
        raise ScanFormatError(f"{path}: unknown PCD DATA encoding {encoding!r}")
    xyz = np.stack([columns["x"], columns["y"], columns["z"]], axis=1)
    return _scan(xyz, _intensity_of(columns), path, "pcd")


def _read_pcd_open3d(path: Path, count: int) -> TlsScan:
    """LZF-compressed PCD: Open3D decodes it and returns an empty cloud when that fails."""
    import open3d as o3d

    cloud = o3d.t.io.read_point_cloud(path)
    got = 0 if "positions" not in cloud.point else int(cloud.point.positions.shape[0])
    if got != count:
        raise ScanFormatError(f"{path}: compressed PCD announces {count} points, decoded {got}")
    columns = {
        name.lower(): cloud.point[name].numpy().reshape(got, -1)[:, 0] for name in cloud.point
    }
    return _scan(cloud.point.positions.numpy(), _intensity_of(columns), path, "pcd")


# --- PTX ------------------------------------------------------------------------------------

_PTX_HEADER_LINES = 10


def _read_ptx(path: Path, scan_index: int) -> TlsScan:
    """Leica PTX: per scan a 10-line header (columns, rows, scanner position, its 3 axes, the
    4x4 registration written row-vector style), then columns*rows lines `x y z i [r g b]`;
    (0, 0, 0) marks a no-return."""
    data = path.read_bytes()
    newlines = np.flatnonzero(np.frombuffer(data, dtype=np.uint8) == ord("\n"))
    starts = np.concatenate([[0], newlines + 1])  # start offset of every line (+ one past end)
    line, pose, count = 0, None, 0
    for index in range(scan_index + 1):
        head = _ptx_lines(path, data, starts, line, _PTX_HEADER_LINES, index)
        cols = _int_or_fail(path, head[0], f"PTX scan {index} column count")
        rows = _int_or_fail(path, head[1], f"PTX scan {index} row count")
        pose = _ptx_pose(path, head[6:10], index)
        count = cols * rows
        line += _PTX_HEADER_LINES
        if index < scan_index:
            line += count
    begin = int(starts[line]) if line < len(starts) else len(data)
    last = line + count
    end = int(starts[last]) if last < len(starts) else len(data)
    body = data[begin:end]
    first = body[: body.find(b"\n")] if b"\n" in body else body
    ncol = len(first.split())
    if ncol not in (4, 7):
        raise ScanFormatError(f"{path}: PTX point lines need 4 or 7 values, found {ncol}")
    table = _parse_table(path, body, ncol, count, " ")
    returned = np.any(table[:, :3] != 0.0, axis=1)
    table = table[returned]
    return _scan(table[:, :3], table[:, 3], path, "ptx", pose)


def _ptx_lines(path: Path, data: bytes, starts, line: int, n: int, index: int) -> list[str]:
    if line + n >= len(starts):
        raise ScanFormatError(f"{path}: PTX file ends inside the header of scan {index}")
    return [
        data[starts[i] : starts[i + 1]].decode("ascii", errors="replace").strip()
        for i in range(line, line + n)
    ]


def _ptx_pose(path: Path, lines: list[str], index: int) -> np.ndarray:
    try:
        M = np.array([[float(v) for v in line.split()] for line in lines])
    except ValueError:
        M = np.empty(0)
    if M.shape != (4, 4):
        raise ScanFormatError(f"{path}: PTX scan {index} header has no 4x4 transform")
    # PTX writes the matrix for row vectors (translation in the last row); accept the
    # column-vector layout too, which some exporters write.
    if np.allclose(M[:3, 3], 0.0) and np.isclose(M[3, 3], 1.0):
        return M.T.copy()
    if np.allclose(M[3, :3], 0.0) and np.isclose(M[3, 3], 1.0):
        return M
    raise ScanFormatError(
        f"{path}: PTX scan {index} transform is not a rigid 4x4 (bad last row/column)"
    )


# --- ASCII XYZ ------------------------------------------------------------------------------

_NUMBER_LINE = re.compile(rb"^\s*[-+.\d]")


def _read_xyz(path: Path, scan_index: int) -> TlsScan:
    """ASCII `x y z [intensity ...]`, separated by whitespace or commas; leading header lines
    (e.g. CloudCompare's `//X,Y,Z`) and `#` comments are skipped, and so is the point-count line
    that starts a `.pts` file (then checked against the rows)."""
    _single_scan(path, scan_index)
    data = path.read_bytes()
    pos, count = _first_number_line(data, 0), None
    first = _line_at(data, pos)
    if len(first.replace(b",", b" ").split()) == 1:  # .pts: the point count, then the rows
        count = _int_or_fail(path, first.decode("ascii", errors="replace"), "point count line")
        nl = data.find(b"\n", pos)
        pos = _first_number_line(data, len(data) if nl < 0 else nl + 1)
        first = _line_at(data, pos)
    if pos >= len(data):
        raise ScanFormatError(f"{path}: no point rows in the file")
    delimiter = "," if b"," in first else " "
    ncol = len(first.replace(b",", b" ").split())
    if ncol < 3:
        raise ScanFormatError(f"{path}: XYZ lines need at least x y z, found {ncol} values")
    table = _parse_table(path, data[pos:], ncol, None, delimiter)
    if count is not None and table.shape[0] != count:
        raise ScanFormatError(
            f"{path}: the count line announces {count} points, found {table.shape[0]}"
        )
    intensity = table[:, 3] if ncol >= 4 else None
    return _scan(table[:, :3], intensity, path, "xyz")


def _first_number_line(data: bytes, pos: int) -> int:
    """Offset of the first line at or after `pos` that starts like a number."""
    while pos < len(data):
        nl = data.find(b"\n", pos)
        nl = len(data) if nl < 0 else nl
        if _NUMBER_LINE.match(data[pos:nl]):
            return pos
        pos = nl + 1
    return len(data)


def _line_at(data: bytes, pos: int) -> bytes:
    nl = data.find(b"\n", pos)
    return data[pos : len(data) if nl < 0 else nl].rstrip(b"\r")


# --- shared helpers -------------------------------------------------------------------------


def _parse_table(
    path: Path, body: bytes, ncol: int, count: int | None, delimiter: str
) -> np.ndarray:
    """Parse ASCII rows of `ncol` numbers (numpy's C parser: vectorised); check `count`, which
    a header declares, against the bytes first: the parser allocates `count` rows up front."""
    if not body.strip():
        raise ScanFormatError(f"{path}: no point rows after the header")
    most = (len(body) + 1) // (2 * ncol)  # a row is at least ncol one-digit numbers, separated
    if count is not None and count > most:
        raise ScanFormatError(
            f"{path}: the header announces {count:,} points, the {len(body):,} bytes of rows "
            f"hold at most {most:,}"
        )
    text = io.StringIO(body.decode("ascii", errors="replace"))
    try:
        table = np.loadtxt(
            text,
            dtype=np.float64,
            delimiter=None if delimiter == " " else delimiter,
            comments="#",
            ndmin=2,
            max_rows=count,
        )
    except ValueError as err:
        raise ScanFormatError(f"{path}: bad point row ({_one_line(err)})") from None
    if table.shape[1] != ncol:
        raise ScanFormatError(f"{path}: expected {ncol} values per row, found {table.shape[1]}")
    if count is not None and table.shape[0] != count:
        raise ScanFormatError(
            f"{path}: truncated: header announces {count} points, found {table.shape[0]}"
        )
    return table


def _intensity_of(columns: dict[str, np.ndarray]) -> np.ndarray | None:
    for name in _INTENSITY_NAMES:
        if name in columns:
            return columns[name]
    return None


def _int_or_fail(path: Path, text: str, what: str) -> int:
    try:
        value = int(text.strip())
    except ValueError:
        raise ScanFormatError(
            f"{path}: {what} must be an integer, found {text.strip()!r}"
        ) from None
    if value < 0:
        raise ScanFormatError(f"{path}: {what} must be >= 0, found {value}")
    return value


def _single_scan(path: Path, scan_index: int) -> None:
    if scan_index != 0:
        raise ScanFormatError(
            f"{path}: {path.suffix} files hold one scan, asked for scan {scan_index}"
        )


def _one_line(err: Exception) -> str:
    text = " ".join(str(err).split())
    return text[:200] or type(err).__name__


READERS: dict[str, Callable[[Path, int], TlsScan]] = {
    ".las": _read_las,
    ".laz": _read_las,
    ".e57": _read_e57,
    ".ply": _read_ply,
    ".pcd": _read_pcd,
    ".ptx": _read_ptx,
    ".xyz": _read_xyz,
    ".txt": _read_xyz,
    ".asc": _read_xyz,
    ".pts": _read_xyz,
}
