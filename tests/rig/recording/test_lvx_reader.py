"""LVX v1.0 / v1.1 reading (rig.recording.LvxReader) against files laid out byte by byte, every
corruption case, and bounded memory."""

from __future__ import annotations

import struct
import tracemalloc

import numpy as np
import pytest

from rig import livox
from rig.errors import FormatError, PacketError
from rig.recording import LvxDevice, LvxReader, LvxWriter
from tests.conftest import (
    PTP_T0,
    imu_packets,
    lvx_file,
    lvx_v10_packet,
    make_packets,
    tele15_stream,
    write,
)
from tests.rig.recording.conftest import devices_like_conftest, packages, two_device_frames

DATA_START_1 = 24 + 5 + 59  # one device, v1.1


def test_read_v11_laid_out_by_hand(tmp_path):
    frames = two_device_frames()
    path = write(tmp_path, "a.lvx", lvx_file(frames, devices=2))
    reader = LvxReader(path)
    assert reader.version == "1.1.0.0" and reader.frame_duration_ms == 50
    assert reader.devices == tuple(devices_like_conftest(2))
    assert reader.data_start == 24 + 5 + 2 * 59
    assert packages(reader) == [pkg for frame in frames for pkg in frame]
    got = list(reader.frames())
    assert [f.index for f in got] == [0, 1, 2, 3]
    assert got[0].offset == reader.data_start
    assert [f.next_offset for f in got[:-1]] == [f.offset for f in got[1:]]
    assert got[-1].next_offset == path.stat().st_size and got[0].devices == reader.devices
    assert [len(f.batch.packets) for f in got] == [3, 2, 0, 2]
    assert got[0].device_index.tolist() == [0, 1, 0]
    payloads = [p for frame in frames for _, p in frame]
    lengths = np.array([len(p) for p in payloads])
    expect = livox.decode_datagrams(
        b"".join(payloads), np.concatenate([[0], np.cumsum(lengths)[:-1]]), lengths
    )
    batch = livox.PacketBatch(
        livox.LidarPoints.concat([b.points for b in reader.chunks()]),
        livox.ImuSamples.concat([b.imu for b in reader.chunks()]),
        np.concatenate([b.packets for b in reader.chunks()]),
    )
    np.testing.assert_array_equal(batch.points.xyz, expect.points.xyz)
    np.testing.assert_array_equal(batch.points.timestamp_ns, expect.points.timestamp_ns)
    np.testing.assert_array_equal(batch.imu.acc, expect.imu.acc)
    # Packet offsets are byte offsets of the datagrams in the file.
    data = path.read_bytes()
    for off, p in zip(batch.packets["offset"].tolist(), payloads):
        assert data[off : off + len(p)] == p


def test_read_v10_laid_out_by_hand(tmp_path):
    rng = np.random.default_rng(4)
    xyz = rng.uniform(-50, 50, (3, 100, 3)).astype(np.float32)
    xyz[0, 7] = 0.0  # no return
    refl = rng.integers(0, 256, (3, 100))
    stamps = [PTP_T0, PTP_T0 + 1_000_000, PTP_T0 + 2_000_000]
    pkts = [lvx_v10_packet(xyz[i], refl[i], stamps[i]) for i in range(3)]
    path = write(tmp_path, "old.lvx", lvx_file([[(0, pkts[0]), (0, pkts[1])], [(0, pkts[2])]],
                                                version=(1, 0, 0, 0)))  # fmt: skip
    reader = LvxReader(path)
    assert reader.version == "1.0.0.0" and reader.data_start == 24 + 1 + 58
    assert reader.devices[0].broadcast_code == "SN0000000000000"
    assert reader.devices[0].extrinsic_enable is False and reader.devices[0].x == pytest.approx(0.1)
    frames = list(reader.frames())
    assert [f.index for f in frames] == [0, 1] and frames[1].offset == 24 + 1 + 58 + 32 + 2 * 1319
    pts = livox.LidarPoints.concat([b.points for b in reader.chunks()])
    np.testing.assert_array_equal(pts.xyz, xyz.reshape(-1, 3))
    assert pts.valid.sum() == 299 and not pts.valid[7]
    np.testing.assert_array_equal(pts.reflectivity, refl.reshape(-1))
    assert (pts.tag == 0).all() and (pts.return_index == 0).all()
    t = pts.timestamp_ns.reshape(3, 100)
    assert (t[:, 0] == stamps).all() and (np.diff(t, axis=1) == 10_000).all()


def test_lvx2_is_recognised_and_refused(tmp_path):
    path = write(tmp_path, "new.lvx2", lvx_file([], version=(2, 0, 0, 0)))
    with pytest.raises(
        FormatError, match=r"LVX2 file \(version 2.0.0.0, Livox Viewer 2, for Mid-360"
    ):
        LvxReader(path)


def good_file(tmp_path, n_frames=3):
    pk = make_packets(2, 2 * n_frames, seed=5)
    imu = imu_packets(n_frames)
    frames = [[(0, pk.payloads()[2 * i]), (0, pk.payloads()[2 * i + 1]), (0, imu.payloads()[i])]
              for i in range(n_frames)]  # fmt: skip
    return bytearray(lvx_file(frames)), frames


def frame_offsets(data: bytes) -> list[int]:
    out, pos = [], DATA_START_1
    while pos < len(data):
        out.append(pos)
        pos = struct.unpack_from("<Q", data, pos + 8)[0]
    return out


HEADER_CASES = [
    (lambda d: d.__setitem__(slice(0, 10), b"livox_tecx"), r"LVX signature is b'livox_tecx'"),
    (lambda d: d.__setitem__(slice(16, 20), bytes([1, 2, 0, 0])), r"LVX version 1.2.0.0, expected 1.0.0.0 or 1.1.0.0"),
    (lambda d: d.__setitem__(slice(16, 20), bytes([3, 0, 0, 0])), r"LVX version 3.0.0.0"),
    (lambda d: d.__setitem__(28, 0), r"LVX device count is 0, expected 1 to 255"),
    (lambda d: d.__setitem__(28, 9), r"LVX device info \d+ has device index \d+, expected below the device count 9"),
]  # fmt: skip


@pytest.mark.parametrize(("corrupt", "message"), HEADER_CASES)
def test_bad_headers(tmp_path, corrupt, message):
    data, _ = good_file(tmp_path)
    corrupt(data)
    path = write(tmp_path, "h.lvx", bytes(data))
    with pytest.raises(FormatError, match=message):
        list(LvxReader(path).chunks())


@pytest.mark.parametrize("cut", [10, 26, 40])
def test_truncated_headers(tmp_path, cut):
    data, _ = good_file(tmp_path)
    with pytest.raises(FormatError, match=r"truncated|needs 24 bytes"):
        LvxReader(write(tmp_path, "t.lvx", bytes(data[:cut])))


def test_bad_magic_is_strict_only(tmp_path):
    data, frames = good_file(tmp_path)
    struct.pack_into("<I", data, 20, 0x12345678)
    path = write(tmp_path, "m.lvx", bytes(data))
    with pytest.raises(
        FormatError, match=r"LVX magic 0x12345678, expected 0xAC0EA767 \(at byte 20\)"
    ):
        LvxReader(path)
    reader = LvxReader(path, strict=False)
    assert reader.bad == {"magic": 1}
    assert packages(reader) == [p for f in frames for p in f]
    assert reader.bad == {"magic": 1}  # a pass resets the counts but keeps the header's


def frame_cases():
    """(corrupt(data, offsets), message, reason, packages kept in lenient mode)."""
    return [
        (lambda d, o: struct.pack_into("<Q", d, o[0], o[0] + 1),
         rf"current_offset {DATA_START_1 + 1}, expected {DATA_START_1} \(the data start\)", "frame", 6),
        (lambda d, o: struct.pack_into("<Q", d, o[1] + 16, 7),
         r"frame_index 7, expected 1", "frame_index", 9),
        (lambda d, o: struct.pack_into("<Q", d, o[1] + 8, o[1] + 10),
         r"next_offset \d+, expected at least \d+", "frame", 6),
        (lambda d, o: struct.pack_into("<Q", d, o[2] + 8, len(d) + 1000),
         r"ends at next_offset \d+, past the end of the \d+-byte file", "truncated", 9),
        (lambda d, o: struct.pack_into("<Q", d, o[2] + 8, 10**9),
         r"a frame of \d+ bytes, expected at most 67108864", "frame", 6),
        (lambda d, o: d.__setitem__(o[1] + 24, 3),
         r"LVX package has device index 3, expected below the device count 1", "device_index", 8),
        (lambda d, o: d.__setitem__(o[1] + 24 + 1363 + 10, 17),
         r"LVX package has data type 17, expected 0 to 8", "data_type", 7),
        (lambda d, o: d.__setitem__(o[1] + 24 + 2 * 1363 + 10, 2),
         r"LVX package needs 1363 bytes, its frame has 43 bytes left", "package", 8),
    ]  # fmt: skip


@pytest.mark.parametrize(("corrupt", "message", "reason", "kept"), frame_cases())
def test_bad_frames_and_packages(tmp_path, corrupt, message, reason, kept):
    data, frames = good_file(tmp_path)
    corrupt(data, frame_offsets(bytes(good_file(tmp_path)[0])))
    path = write(tmp_path, "f.lvx", bytes(data))
    with pytest.raises(FormatError, match=message) as err:
        list(LvxReader(path).chunks())
    assert err.value.offset is not None and DATA_START_1 <= err.value.offset < len(data)
    reader = LvxReader(path, strict=False)
    got = packages(reader)
    assert len(got) == kept
    assert reason in reader.bad
    assert all(p in [q for f in frames for q in f] for p in got)


def test_bad_packet_inside_a_package_names_its_file_offset(tmp_path):
    data, _ = good_file(tmp_path)
    offsets = frame_offsets(bytes(data))
    data[offsets[1] + 24 + 1] = 4  # version byte of the first datagram of frame 1
    path = write(tmp_path, "p.lvx", bytes(data))
    with pytest.raises(PacketError, match="Livox packet version 4, expected 5") as err:
        list(LvxReader(path).chunks())
    assert err.value.offset == offsets[1] + 24 + 1
    batches = list(LvxReader(path, strict=False).chunks())
    assert sum(b.bad.get("version", 0) for b in batches) == 1
    assert sum(len(b.packets) for b in batches) == 8


@pytest.mark.parametrize("cut", [-1, -500, -1363, -1406])
def test_truncated_file(tmp_path, cut):
    data, frames = good_file(tmp_path)
    path = write(tmp_path, "t.lvx", bytes(data[:cut]))
    with pytest.raises(FormatError, match="truncated"):
        list(LvxReader(path).chunks())
    reader = LvxReader(path, strict=False)
    got = packages(reader)
    assert got == [p for f in frames for p in f][: len(got)] and len(got) >= 6
    assert "truncated" in reader.bad


def test_truncated_inside_a_frame_header(tmp_path):
    data, _ = good_file(tmp_path)
    offsets = frame_offsets(bytes(data))
    path = write(tmp_path, "t.lvx", bytes(data[: offsets[2] + 10]))
    with pytest.raises(FormatError, match="a 24-byte frame header at byte"):
        list(LvxReader(path).chunks())
    reader = LvxReader(path, strict=False)
    assert len(packages(reader)) == 6 and reader.bad == {"truncated": 1}


def test_lenient_resyncs_after_a_garbled_frame_header(tmp_path):
    data, frames = good_file(tmp_path, 5)
    offsets = frame_offsets(bytes(data))
    data[offsets[2] : offsets[2] + 24] = bytes(range(24))
    reader = LvxReader(write(tmp_path, "g.lvx", bytes(data)), strict=False)
    got = packages(reader)
    flat = [p for f in frames for p in f]
    assert got == flat[:6] + flat[9:]
    assert reader.bad == {"frame": 1, "resync": 1, "frame_index": 1}


def test_reading_is_memory_bounded(tmp_path):
    """tracemalloc peak while reading a multi-second file stays a few frames' worth and does not
    grow with the file."""
    stream = tele15_stream(2500, seed=6)  # 1 s
    with LvxWriter(tmp_path / "long.lvx", [LvxDevice()]) as w:
        for k in range(6):  # 6 s, ~20 MB: shift the stamps by 1 s per copy
            rows = [bytearray(p) for p in stream.payloads]
            for r in rows:
                struct.pack_into("<Q", r, 10, struct.unpack_from("<Q", r, 10)[0] + k * 10**9)
            w.write_many(rows)
    with LvxWriter(tmp_path / "short.lvx", [LvxDevice()]) as w:
        w.write_many(stream.payloads)
    frame_bytes = (tmp_path / "short.lvx").stat().st_size / 20  # 20 frames of 50 ms

    def peak(path, **kw) -> int:
        tracemalloc.start()
        n = 0
        for batch in LvxReader(path, **kw).chunks():
            n += len(batch.points)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        assert n > 0
        return top

    long_peak, short_peak = peak(tmp_path / "long.lvx"), peak(tmp_path / "short.lvx")
    assert (tmp_path / "long.lvx").stat().st_size > 19e6
    assert long_peak < 1.25 * short_peak + 256 * 1024  # does not grow with the file
    # The default block is ~1 MiB (~6 frames); read, walked and decoded it needs ~7x that.
    assert long_peak < 8 * 2**20
    # Frame by frame: the peak is a few frames' worth.
    frame_peak = peak(tmp_path / "long.lvx", batch_bytes=0)
    assert frame_peak < 8 * frame_bytes
