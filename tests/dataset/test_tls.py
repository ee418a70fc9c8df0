"""TLS readers: every format round-trips from a file written here, every broken file is refused."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from dataset.errors import ScanFormatError
from dataset.tls import READERS, TlsScan, read_tls

# Geo-referenced coordinates: float32 would lose the millimetres, the readers must not.
ORIGIN = np.array([651_234.125, 5_412_345.5, 312.25])


def _cloud(n: int = 500, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    xyz = ORIGIN + rng.uniform(-50, 50, size=(n, 3))
    xyz = np.round(xyz, 3)  # on the millimetre grid that LAS stores exactly
    return xyz, rng.uniform(-20, 40, size=n).astype(np.float32)


# --- writers (ours, or the formats' own libraries) -----------------------------------------


def write_las(path, xyz, intensity):
    import laspy

    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales = [0.001, 0.001, 0.001]
    header.offsets = np.floor(xyz.min(axis=0))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.intensity = np.round(intensity - intensity.min()).astype(np.uint16)
    las.write(path)  # .laz goes through lazrs
    return las.intensity.astype(np.float32)


def write_e57(path, xyz, intensity, *, rotation=None, translation=None, invalid=None):
    """pye57 stores single-precision coordinates: E57 exports are scanner-local, with a pose."""
    import pye57

    data = {"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2],
            "intensity": intensity.astype(np.float64)}  # fmt: skip
    if invalid is not None:
        data["cartesianInvalidState"] = invalid.astype(np.int8)
    with pye57.E57(str(path), mode="w") as e57:
        e57.write_scan_raw(data, rotation=rotation, translation=translation)


def write_ply(path, xyz, intensity, *, encoding="binary_little_endian"):
    header = (
        f"ply\nformat {encoding} 1.0\ncomment written by the test\nelement vertex {len(xyz)}\n"
        "property double x\nproperty double y\nproperty double z\nproperty float intensity\n"
        "element face 0\nproperty list uchar int vertex_indices\nend_header\n"
    )
    if encoding == "ascii":
        rows = "".join(
            f"{x!r} {y!r} {z!r} {i!r}\n" for (x, y, z), i in zip(xyz.tolist(), intensity.tolist())
        )
        path.write_bytes(header.encode() + rows.encode())
        return
    order = "<" if encoding == "binary_little_endian" else ">"
    dtype = np.dtype(
        [("x", order + "f8"), ("y", order + "f8"), ("z", order + "f8"), ("i", order + "f4")]
    )
    table = np.empty(len(xyz), dtype=dtype)
    table["x"], table["y"], table["z"], table["i"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity
    path.write_bytes(header.encode() + table.tobytes())


def write_pcd(path, xyz, intensity, *, encoding="binary"):
    header = (
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 8 8 8 4\nTYPE F F F F\n"
        f"COUNT 1 1 1 1\nWIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
        f"POINTS {len(xyz)}\nDATA {encoding}\n"
    )
    if encoding == "ascii":
        rows = "".join(
            f"{x!r} {y!r} {z!r} {i!r}\n" for (x, y, z), i in zip(xyz.tolist(), intensity.tolist())
        )
        path.write_bytes(header.encode() + rows.encode())
        return
    dtype = np.dtype([("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("i", "<f4")])
    table = np.empty(len(xyz), dtype=dtype)
    table["x"], table["y"], table["z"], table["i"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], intensity
    path.write_bytes(header.encode() + table.tobytes())


def write_open3d(path, xyz, intensity, **kwargs):
    import open3d as o3d

    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(xyz))
    cloud.point.intensity = o3d.core.Tensor(intensity.reshape(-1, 1))
    assert o3d.t.io.write_point_cloud(str(path), cloud, **kwargs)


def _ptx_scan_text(xyz, intensity, T, *, rgb=False, misses=0):
    """One PTX scan block: a (cols x rows) grid, `misses` of its cells no-returns (0 0 0)."""
    cols, rows = len(xyz) + misses, 1
    head = [str(cols), str(rows), " ".join(map(repr, T[:3, 3].tolist()))]
    head += [" ".join(map(repr, T[:3, k].tolist())) for k in range(3)]
    head += [
        " ".join(map(repr, row)) for row in T.T.tolist()
    ]  # row-vector layout, as PTX writes it
    extra = " 10 20 30" if rgb else ""
    lines = [
        f"{x!r} {y!r} {z!r} {i!r}{extra}" for (x, y, z), i in zip(xyz.tolist(), intensity.tolist())
    ]
    lines[1:1] = [f"0 0 0 0.5{extra}"] * misses
    return "\n".join(head + lines) + "\n"


def write_xyz(path, xyz, intensity, *, sep=" ", header=""):
    rows = "".join(
        f"{x!r}{sep}{y!r}{sep}{z!r}{sep}{i!r}\n"
        for (x, y, z), i in zip(xyz.tolist(), intensity.tolist())
    )
    path.write_text(header + rows)


# --- round trips ----------------------------------------------------------------------------


def _assert_same(scan: TlsScan, xyz, intensity, fmt, atol=0.0):
    assert scan.format == fmt
    assert scan.points.dtype == np.float64 and scan.points.shape == xyz.shape
    np.testing.assert_allclose(scan.points, xyz, rtol=0, atol=atol)
    assert scan.intensity is not None and scan.intensity.dtype == np.float32
    np.testing.assert_allclose(scan.intensity, intensity, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_las_laz_round_trip_keeps_millimetres(tmp_path, suffix):
    xyz, intensity = _cloud()
    stored = write_las(tmp_path / f"scan{suffix}", xyz, intensity)
    _assert_same(read_tls(tmp_path / f"scan{suffix}"), xyz, stored, suffix[1:], atol=1e-6)


def test_e57_round_trip_reports_pose_without_applying_it(tmp_path):
    xyz, intensity = _cloud()
    xyz -= ORIGIN
    # pye57 takes a (w, x, y, z) quaternion: 90 degrees about z, then a translation
    q = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
    write_e57(tmp_path / "scan.e57", xyz, intensity, rotation=q, translation=np.array([1.0, 2, 3]))
    scan = read_tls(tmp_path / "scan.e57")
    _assert_same(scan, xyz, intensity, "e57", atol=1e-5)
    expected = np.eye(4)
    expected[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    expected[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(scan.pose, expected, atol=1e-12)


def test_e57_drops_invalid_points(tmp_path):
    xyz, intensity = _cloud(100)
    xyz -= ORIGIN
    invalid = np.zeros(100, bool)
    invalid[::3] = True
    write_e57(tmp_path / "scan.e57", xyz, intensity, invalid=invalid)
    scan = read_tls(tmp_path / "scan.e57")
    _assert_same(scan, xyz[~invalid], intensity[~invalid], "e57", atol=1e-5)
    assert scan.pose is not None  # pye57 always writes a pose (identity here)
    np.testing.assert_allclose(scan.pose, np.eye(4), atol=1e-12)


def test_e57_scan_index_out_of_range(tmp_path):
    xyz, intensity = _cloud(50)
    write_e57(tmp_path / "scan.e57", xyz, intensity)
    with pytest.raises(ScanFormatError, match="asked for scan 3, the file holds 1"):
        read_tls(tmp_path / "scan.e57", scan_index=3)


@pytest.mark.parametrize("encoding", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_ply_round_trip(tmp_path, encoding):
    xyz, intensity = _cloud()
    write_ply(tmp_path / "scan.ply", xyz, intensity, encoding=encoding)
    _assert_same(read_tls(tmp_path / "scan.ply"), xyz, intensity, "ply")


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_pcd_round_trip(tmp_path, encoding):
    xyz, intensity = _cloud()
    write_pcd(tmp_path / "scan.pcd", xyz, intensity, encoding=encoding)
    _assert_same(read_tls(tmp_path / "scan.pcd"), xyz, intensity, "pcd")


@pytest.mark.parametrize(
    ("suffix", "kwargs"),
    [(".ply", {}), (".ply", {"write_ascii": True}), (".pcd", {}), (".pcd", {"compressed": True})],
)
def test_files_written_by_open3d_read_back(tmp_path, suffix, kwargs):
    xyz, intensity = _cloud()
    atol = 0.0
    if kwargs.get("write_ascii"):
        # Open3D's ASCII PLY writer prints 6 significant digits: only scanner-local
        # coordinates survive it (a geo-referenced one would be off by metres)
        xyz, atol = xyz - ORIGIN, 1e-4
    write_open3d(tmp_path / f"scan{suffix}", xyz, intensity, **kwargs)
    _assert_same(read_tls(tmp_path / f"scan{suffix}"), xyz, intensity, suffix[1:], atol=atol)


@pytest.mark.parametrize("rgb", [False, True])
def test_ptx_round_trip_drops_no_returns_and_reads_the_transform(tmp_path, rgb):
    xyz, intensity = _cloud()
    intensity = np.round(intensity / 100, 4).astype(np.float32)
    T = np.eye(4)
    T[:3, :3] = [[0, 0, 1], [1, 0, 0], [0, 1, 0]]
    T[:3, 3] = [10.0, -5.0, 2.5]
    (tmp_path / "scan.ptx").write_text(_ptx_scan_text(xyz, intensity, T, rgb=rgb, misses=7))
    scan = read_tls(tmp_path / "scan.ptx")
    _assert_same(scan, xyz, intensity, "ptx")
    np.testing.assert_array_equal(scan.pose, T)


def test_ptx_second_scan(tmp_path):
    (xyz0, i0), (xyz1, i1) = _cloud(30, seed=1), _cloud(40, seed=2)
    i0, i1 = (np.round(i / 100, 3).astype(np.float32) for i in (i0, i1))
    T1 = np.eye(4)
    T1[:3, 3] = [1.0, 2.0, 3.0]
    text = _ptx_scan_text(xyz0, i0, np.eye(4), misses=2) + _ptx_scan_text(xyz1, i1, T1, misses=3)
    (tmp_path / "two.ptx").write_text(text)
    _assert_same(read_tls(tmp_path / "two.ptx", scan_index=0), xyz0, i0, "ptx")
    second = read_tls(tmp_path / "two.ptx", scan_index=1)
    _assert_same(second, xyz1, i1, "ptx")
    np.testing.assert_array_equal(second.pose, T1)


@pytest.mark.parametrize(
    ("sep", "header", "suffix"),
    [(" ", "", ".xyz"), (",", "//X,Y,Z,Intensity\n", ".txt"), ("\t", "# comment\n", ".asc")],
)
def test_xyz_round_trip(tmp_path, sep, header, suffix):
    xyz, intensity = _cloud()
    write_xyz(tmp_path / f"scan{suffix}", xyz, intensity, sep=sep, header=header)
    _assert_same(read_tls(tmp_path / f"scan{suffix}"), xyz, intensity, "xyz")


def test_xyz_without_intensity_and_pts_count_line(tmp_path):
    xyz, intensity = _cloud(20)
    (tmp_path / "a.xyz").write_text("".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in xyz.tolist()))
    scan = read_tls(tmp_path / "a.xyz")
    np.testing.assert_array_equal(scan.points, xyz)
    assert scan.intensity is None
    write_xyz(tmp_path / "b.pts", xyz, intensity, header=f"{len(xyz)}\n")
    _assert_same(read_tls(tmp_path / "b.pts"), xyz, intensity, "xyz")
    write_xyz(tmp_path / "c.pts", xyz, intensity, header=f"{len(xyz) + 1}\n")
    with pytest.raises(ScanFormatError, match="announces 21 points, found 20"):
        read_tls(tmp_path / "c.pts")


# --- corruption -----------------------------------------------------------------------------


def _truncate(path, fraction=0.6):
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_truncated_las(tmp_path, suffix):
    xyz, intensity = _cloud()
    write_las(tmp_path / f"scan{suffix}", xyz, intensity)
    _truncate(tmp_path / f"scan{suffix}")
    # LAS: the point records are counted before they are read; LAZ: lazrs finds the end.
    message = "header announces 500 points of 34 bytes" if suffix == ".las" else "not a readable"
    with pytest.raises(ScanFormatError, match=message):
        read_tls(tmp_path / f"scan{suffix}")


def _declaring(kind: str, tmp_path) -> Path:
    """A scan of a few hundred bytes whose header declares 10^12 points (4e9 for LAS 1.2)."""
    path = tmp_path / f"bomb.{kind}"
    row = "1 2 3 4\n"
    if kind == "ply":
        head = "ply\nformat ascii 1.0\nelement vertex 1000000000000\nproperty float x\n"
        path.write_text(
            head + "property float y\nproperty float z\nproperty float i\nend_header\n" + row
        )
    elif kind == "pcd":
        head = "VERSION 0.7\nFIELDS x y z i\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
        path.write_text(head + "POINTS 1000000000000\nDATA ascii\n" + row)
    elif kind == "ptx":
        pose = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
        path.write_text("1000000\n1000000\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n" + pose + row)
    else:
        xyz, intensity = _cloud(3)
        write_las(path, xyz, intensity)
        data = bytearray(path.read_bytes())
        data[107:111] = (4_000_000_000).to_bytes(4, "little")  # LAS 1.2: the point count
        path.write_bytes(bytes(data))
    return path


@pytest.mark.parametrize("kind", ["ply", "pcd", "ptx", "las", "laz"])
def test_a_header_declaring_more_points_than_the_file_holds_allocates_nothing(tmp_path, kind):
    """Refused with the declared count, not by a MemoryError after asking for terabytes."""
    with pytest.raises(ScanFormatError) as err:
        read_tls(_declaring(kind, tmp_path))
    message = str(err.value)
    assert "MemoryError" not in message
    if kind != "laz":  # LAZ is read in chunks: lazrs runs out of data after the first
        assert re.search(r"announces (1,000,000,000,000|4,000,000,000) points", message)


def test_garbage_e57(tmp_path):
    (tmp_path / "scan.e57").write_bytes(b"ASTM-E57" + bytes(range(256)) * 8)
    with pytest.raises(ScanFormatError, match="not a readable E57 file"):
        read_tls(tmp_path / "scan.e57")


@pytest.mark.parametrize("suffix", sorted(READERS))
def test_empty_file_of_every_format(tmp_path, suffix):
    (tmp_path / f"empty{suffix}").write_bytes(b"")
    with pytest.raises(ScanFormatError, match="empty file"):
        read_tls(tmp_path / f"empty{suffix}")


def test_missing_file_and_unknown_suffix(tmp_path):
    with pytest.raises(ScanFormatError, match="no such scan file"):
        read_tls(tmp_path / "absent.las")
    (tmp_path / "scan.rxp").write_bytes(b"\x00" * 64)
    with pytest.raises(ScanFormatError, match=r"unknown scan format '\.rxp' \(expected one of"):
        read_tls(tmp_path / "scan.rxp")


def test_garbage_ply(tmp_path):
    (tmp_path / "scan.ply").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(200))
    with pytest.raises(ScanFormatError, match="not a PLY file"):
        read_tls(tmp_path / "scan.ply")


def test_truncated_binary_ply(tmp_path):
    xyz, intensity = _cloud(100)
    write_ply(tmp_path / "scan.ply", xyz, intensity)
    _truncate(tmp_path / "scan.ply")
    with pytest.raises(ScanFormatError, match="truncated PLY: 100 vertices need 2800 bytes"):
        read_tls(tmp_path / "scan.ply")


def test_truncated_and_garbled_ascii_ply(tmp_path):
    xyz, intensity = _cloud(100)
    write_ply(tmp_path / "scan.ply", xyz, intensity, encoding="ascii")
    good = (tmp_path / "scan.ply").read_bytes()
    _truncate(tmp_path / "scan.ply", 0.5)
    with pytest.raises(ScanFormatError, match=r"truncated|bad point row"):
        read_tls(tmp_path / "scan.ply")
    lines = good.split(b"\n")
    lines[20] = b"1.0 two 3.0 4.0"
    (tmp_path / "scan.ply").write_bytes(b"\n".join(lines))
    with pytest.raises(ScanFormatError, match="bad point row"):
        read_tls(tmp_path / "scan.ply")


def test_ply_without_xyz(tmp_path):
    header = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float u\nend_header\n1.0\n"
    (tmp_path / "scan.ply").write_bytes(header)
    with pytest.raises(ScanFormatError, match="no vertex element with x, y, z"):
        read_tls(tmp_path / "scan.ply")


def test_truncated_pcd(tmp_path):
    xyz, intensity = _cloud(100)
    write_pcd(tmp_path / "scan.pcd", xyz, intensity)
    _truncate(tmp_path / "scan.pcd", 0.7)
    with pytest.raises(ScanFormatError, match="truncated PCD: 100 points need 2800 bytes"):
        read_tls(tmp_path / "scan.pcd")
    write_open3d(tmp_path / "c.pcd", xyz, intensity, compressed=True)
    _truncate(tmp_path / "c.pcd", 0.7)
    with pytest.raises(ScanFormatError, match="compressed PCD announces 100 points, decoded 0"):
        read_tls(tmp_path / "c.pcd")
    (tmp_path / "g.pcd").write_bytes(b"hello\nworld\n")
    with pytest.raises(ScanFormatError, match="no DATA line"):
        read_tls(tmp_path / "g.pcd")


def test_bad_ptx_headers(tmp_path):
    xyz, _ = _cloud(10)
    good = _ptx_scan_text(xyz, np.zeros(10, np.float32), np.eye(4)).split("\n")
    cases = {
        "cols": (["ten", *good[1:]], "column count must be an integer, found 'ten'"),
        "matrix": ([*good[:6], "1 0 0", *good[7:]], "header has no 4x4 transform"),
        "rigid": ([*good[:9], "1 2 3 0", *good[10:]], "transform is not a rigid 4x4"),
        "short": (good[:5], "ends inside the header of scan 0"),
        "body": (good[:15], "truncated: header announces 10 points, found 5"),
        "width": ([*good[:10], "1 2 3", *good[11:]], "need 4 or 7 values, found 3"),
    }
    for name, (lines, message) in cases.items():
        (tmp_path / f"{name}.ptx").write_text("\n".join(lines))
        with pytest.raises(ScanFormatError, match=message):
            read_tls(tmp_path / f"{name}.ptx")


def test_ptx_with_only_no_returns(tmp_path):
    text = "2\n1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
    (tmp_path / "void.ptx").write_text(text + "0 0 0 0.5\n0 0 0 0.5\n")
    with pytest.raises(ScanFormatError, match="holds no valid point"):
        read_tls(tmp_path / "void.ptx")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("1 2 3 4\n5 6 7 8\n9 x 11 12\n", "bad point row"),
        ("1 2\n3 4\n", "need at least x y z, found 2"),
        ("1 2 3 4\n5 6 7\n", "bad point row"),
        ("// X Y Z\n", "no point rows"),
    ],
)
def test_bad_xyz_rows(tmp_path, text, match):
    (tmp_path / "a.xyz").write_text(text)
    with pytest.raises(ScanFormatError, match=match):
        read_tls(tmp_path / "a.xyz")


def test_non_finite_points_are_dropped(tmp_path):
    (tmp_path / "a.xyz").write_text("1 2 3 4\nnan 6 7 8\n9 10 inf 12\n13 14 15 16\n")
    scan = read_tls(tmp_path / "a.xyz")
    np.testing.assert_array_equal(scan.points, [[1, 2, 3], [13, 14, 15]])
    np.testing.assert_array_equal(scan.intensity, [4, 16])
