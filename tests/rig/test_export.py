"""Point export (PLY, LAS, CSV) read back with independent readers, streaming memory, and
conversion pcap <-> LVX bit for bit on the payloads."""

from __future__ import annotations

import itertools
import os
import tracemalloc

import laspy
import numpy as np
import pytest

from rig.errors import FormatError, PacketError
from rig.export import CSV_COLUMNS, convert_recording, read_ply, write_csv, write_las, write_ply
from rig.files import OutputError
from rig.livox import LidarPoints, decode_datagrams
from rig.lvx import LvxReader
from rig.pcap import PcapReader
from tests.conftest import (
    PTP_T0,
    REAL_CAPTURE,
    lvx_file,
    make_packets,
    pcap_file,
    requires_real_capture,
    tele15_stream,
    udp_frame,
    write,
)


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


# --- conversion ----------------------------------------------------------------------------------


def payloads_of_pcap(path, **kw) -> list[bytes]:
    return [p for c in PcapReader(path, **kw).datagram_chunks() for p in c.payloads()]


def payloads_of_lvx(path) -> list[bytes]:
    return [p.payload for p in LvxReader(path).packages()]


def test_pcap_to_lvx_to_pcap_is_bit_for_bit(tmp_path):
    stream = tele15_stream(600, seed=4)
    other = make_packets(2, 5, seed=5, start_ns=PTP_T0 + 10_000)
    frames = [(PTP_T0 + 10 * i, udp_frame(p)) for i, p in enumerate(stream.payloads)]
    # A second LiDAR at another address and some foreign traffic.
    frames += [(PTP_T0 + 10**6 + i, udp_frame(p, src=("10.222.1.13", 60001)))
               for i, p in enumerate(other.payloads())]  # fmt: skip
    frames.insert(3, (PTP_T0, udp_frame(b"dns?", dst=("10.222.1.1", 53))))
    src = write(tmp_path, "in.pcap", pcap_file(frames))
    expected = payloads_of_pcap(src)
    result = convert_recording(src, tmp_path / "mid.lvx")
    assert result.datagrams == len(expected) == len(stream.payloads) + 5
    assert result.skipped == {"non_livox": 1}
    reader = LvxReader(tmp_path / "mid.lvx")
    assert payloads_of_lvx(tmp_path / "mid.lvx") == expected
    assert len(reader.devices) == 2
    assert [p.device_index for p in reader.packages()][-5:] == [1] * 5
    convert_recording(tmp_path / "mid.lvx", tmp_path / "out.pcap")
    assert payloads_of_pcap(tmp_path / "out.pcap") == expected
    # PTP stamps look like Unix time: they become the capture times.
    chunk = next(PcapReader(tmp_path / "out.pcap").datagram_chunks())
    batch = decode_datagrams(chunk.buf, chunk.offsets, chunk.lengths)
    np.testing.assert_array_equal(chunk.capture_ns, batch.packets["timestamp_ns"])
    ports = chunk.src_port[batch.packets["data_type"] == 6]
    assert set(ports.tolist()) == {60003}


def test_lvx_to_pcap_without_unix_stamps_uses_the_file_time(tmp_path):
    pk = make_packets(2, 3, seed=6, start_ns=342_307_696_760, timestamp_type=0)
    src = write(tmp_path, "a.lvx", lvx_file([[(0, p) for p in pk.payloads()]]))
    os.utime(src, ns=(1_700_000_000_000_000_000, 1_700_000_000_000_000_000))
    convert_recording(src, tmp_path / "a.pcap")
    chunk = next(PcapReader(tmp_path / "a.pcap").datagram_chunks())
    expect = 1_700_000_000_000_000_000 + (pk.stamps_ns - pk.stamps_ns[0])
    np.testing.assert_array_equal(chunk.capture_ns, expect)


@requires_real_capture
def test_real_capture_round_trips_through_lvx(tmp_path):
    expected = payloads_of_pcap(REAL_CAPTURE)
    convert_recording(REAL_CAPTURE, tmp_path / "real.lvx")
    assert payloads_of_lvx(tmp_path / "real.lvx") == expected
    convert_recording(tmp_path / "real.lvx", tmp_path / "real.pcap")
    assert payloads_of_pcap(tmp_path / "real.pcap") == expected
    again = [p for c in PcapReader(tmp_path / "real.pcap").datagram_chunks() for p in c.payloads()]
    assert len(again) == 1000


@pytest.mark.parametrize("suffix", [".ply", ".las", ".csv"])
def test_convert_exports_points(tmp_path, suffix):
    pk = make_packets(2, 4, seed=7)
    src = write(tmp_path, "a.pcap", pcap_file([(PTP_T0, udp_frame(p)) for p in pk.payloads()]))
    result = convert_recording(src, tmp_path / f"a{suffix}")
    assert result.points == int(pk.valid.sum())


def test_convert_bad_input_leaves_nothing(tmp_path):
    pk = make_packets(2, 3, seed=8).payloads()
    bad = bytearray(pk[1])
    bad[9] = 2
    data = lvx_file([[(0, pk[0]), (0, pk[1])], [(0, pk[2][:-100])]])
    src = write(tmp_path, "bad.lvx", data)
    for out in ("o.pcap", "o.lvx", "o.ply"):
        with pytest.raises(FormatError, match="LVX package needs 1363 bytes"):
            convert_recording(src, tmp_path / out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.lvx"]
    result = convert_recording(src, tmp_path / "ok.pcap", strict=False)
    assert result.datagrams == 2 and result.bad == {"package": 1}
    with pytest.raises(FormatError, match=r"expected an output ending in .pcap, .lvx, .ply"):
        convert_recording(src, tmp_path / "o.txt")


def test_convert_refuses_to_overwrite_its_input(tmp_path):
    src = write(tmp_path, "in.pcap", stream_pcap())
    before = src.read_bytes()
    with pytest.raises(FormatError, match="is the input file"):
        convert_recording(src, tmp_path / "." / "in.pcap")
    assert src.read_bytes() == before


def test_output_in_a_missing_or_file_folder_is_a_typed_error(tmp_path):
    src = write(tmp_path, "in.pcap", stream_pcap())
    (tmp_path / "afile").write_bytes(b"")
    for out in (tmp_path / "nodir" / "x.lvx", tmp_path / "afile" / "x.csv"):
        with pytest.raises(OutputError, match=f"cannot write {out}"):
            convert_recording(src, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "in.pcap"]


def stream_pcap() -> bytes:
    stream = tele15_stream(30)
    return pcap_file([(int(t), udp_frame(p)) for t, p in zip(stream.stamps_ns, stream.payloads)])
