"""Point export (PLY, LAS, CSV) read back with independent readers, and streaming memory."""

from __future__ import annotations

import itertools
import tracemalloc

import laspy
import numpy as np
import pytest

from rig.errors import PacketError
from rig.livox import LidarPoints, decode_datagrams
from rig.recording import CSV_COLUMNS, read_ply, write_csv, write_las, write_ply
from tests.conftest import make_packets


def points_of(data_type=7, n=4, seed=0) -> LidarPoints:
    pk = make_packets(data_type, n, seed=seed, zero_fraction=0.1)
    rows = pk.rows
    batch = decode_datagrams(
        rows.reshape(-1), np.arange(len(rows)) * rows.shape[1], np.full(len(rows), rows.shape[1])
    )
    return batch.points


def chunks(pts: LidarPoints, k: int = 3) -> list[LidarPoints]:
    bounds = np.linspace(0, len(pts), k + 1).astype(int)
    return [pts.select(slice(a, b)) for a, b in itertools.pairwise(bounds)]


def test_ply_round_trip_and_cross_check(tmp_path):
    pts = points_of()
    real = pts.select(pts.valid)
    n = write_ply(tmp_path / "p.ply", iter(chunks(pts)))
    assert n == len(real) < len(pts)
    v = read_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(np.column_stack([v["x"], v["y"], v["z"]]), real.xyz)
    np.testing.assert_array_equal(v["reflectivity"], real.reflectivity)
    np.testing.assert_array_equal(v["tag"], real.tag)
    np.testing.assert_array_equal(v["return_index"], real.return_index)
    np.testing.assert_allclose(v["timestamp"], real.timestamp_ns * 1e-9, rtol=0, atol=1e-6)
    import trimesh  # an independent PLY parser (slow to import, so only here)

    cloud = trimesh.load(tmp_path / "p.ply")
    np.testing.assert_allclose(cloud.vertices, real.xyz, atol=1e-6)
    header = (tmp_path / "p.ply").read_bytes()[:400].decode("ascii", "replace")
    assert "format binary_little_endian 1.0" in header and f"element vertex {n:012d}" in header


def test_las_round_trip(tmp_path):
    pts = points_of(7, 6, seed=1)
    real = pts.select(pts.valid)
    n = write_las(tmp_path / "p.las", iter(chunks(pts)))
    las = laspy.read(tmp_path / "p.las")
    assert n == len(real) == las.header.point_count
    assert las.header.version.major == 1 and las.header.version.minor == 4
    assert las.header.point_format.id == 6
    np.testing.assert_allclose(np.column_stack([las.x, las.y, las.z]), real.xyz, atol=6e-4)
    np.testing.assert_array_equal(np.asarray(las.intensity), real.reflectivity.astype(int) * 257)
    np.testing.assert_array_equal(np.asarray(las.return_number), real.return_index + 1)
    assert set(np.asarray(las.number_of_returns).tolist()) == {3}
    np.testing.assert_allclose(np.asarray(las.gps_time), real.timestamp_ns * 1e-9, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(las.reflectivity), real.reflectivity)
    np.testing.assert_array_equal(np.asarray(las.tag), real.tag)


def test_csv_round_trip(tmp_path):
    pts = points_of(2, 3, seed=2)
    real = pts.select(pts.valid)
    n = write_csv(tmp_path / "p.csv", iter(chunks(pts)))
    lines = (tmp_path / "p.csv").read_text().splitlines()
    assert lines[0] == ",".join(CSV_COLUMNS) == "x,y,z,reflectivity,tag,return_index,timestamp_ns"
    assert len(lines) == n + 1 == len(real) + 1
    table = np.loadtxt(tmp_path / "p.csv", delimiter=",", skiprows=1, dtype=np.float64)
    np.testing.assert_allclose(table[:, :3], real.xyz, atol=5e-4)
    np.testing.assert_array_equal(table[:, 3:6].astype(int), np.column_stack(
        [real.reflectivity, real.tag, real.return_index]))  # fmt: skip
    assert [int(line.rsplit(",", 1)[1]) for line in lines[1:]] == real.timestamp_ns.tolist()


@pytest.mark.parametrize("writer", [write_ply, write_csv])
def test_export_streams(tmp_path, writer):
    """Memory does not grow with the number of chunks: chunks are written as they arrive."""
    base = points_of(2, 25, seed=3)  # 2,400 points a chunk

    def peak(k: int) -> int:
        tracemalloc.start()
        writer(tmp_path / f"s{k}", (base for _ in range(k)))
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    small, large = peak(2), peak(20)
    assert large < 1.3 * small
    assert (tmp_path / "s20").stat().st_size > 9 * (tmp_path / "s2").stat().st_size


def test_exports_leave_no_file_on_error(tmp_path):
    def failing():
        yield points_of()
        raise PacketError("bad packet")

    for writer, name in ((write_ply, "a.ply"), (write_csv, "a.csv"), (write_las, "a.las")):
        with pytest.raises(PacketError):
            writer(tmp_path / name, failing())
    assert list(tmp_path.iterdir()) == []
