"""The LVX v1.1 writer (rig.recording.LvxWriter): byte-identical to the documented layout, frames
cut by packet stamps, round trips, and the device infos it writes."""

from __future__ import annotations

import pytest

from rig.errors import FormatError, PacketError
from rig.recording import MAX_FRAME_PACKAGES, LvxDevice, LvxReader, LvxWriter
from tests.conftest import (
    PTP_T0,
    frames_by_stamp,
    imu_packets,
    lvx_file,
    make_packets,
    tele15_stream,
)
from tests.rig.recording.conftest import devices_like_conftest, packages, two_device_frames


def test_writer_output_is_the_documented_layout(tmp_path):
    stream = tele15_stream(400, seed=3)  # 160 ms of points and IMU: 4 frames of 50 ms
    groups = frames_by_stamp(stream.stamps_ns)
    expected = lvx_file([[(0, stream.payloads[i]) for i in g] for g in groups], devices=1)
    with LvxWriter(tmp_path / "w.lvx", devices_like_conftest(1)) as w:
        w.write_many(stream.payloads[:100])
        for p in stream.payloads[100:150]:
            w.write(p)
        w.write_many(stream.payloads[150:])
    assert len(groups) == 4 and w.frames == 4 and w.count == len(stream.payloads)
    assert (tmp_path / "w.lvx").read_bytes() == expected


def test_write_many_takes_an_array_of_rows(tmp_path):
    pk = make_packets(2, 50, seed=8)
    with LvxWriter(tmp_path / "a.lvx", [LvxDevice()]) as w:
        w.write_many(pk.rows)
    with LvxWriter(tmp_path / "b.lvx", [LvxDevice()]) as w:
        w.write_many(pk.payloads())
    assert (tmp_path / "a.lvx").read_bytes() == (tmp_path / "b.lvx").read_bytes()
    assert packages(LvxReader(tmp_path / "a.lvx")) == [(0, p) for p in pk.payloads()]


def test_writer_round_trip_two_devices(tmp_path):
    frames = two_device_frames()
    flat = [pkg for frame in frames for pkg in frame]
    with LvxWriter(tmp_path / "d.lvx", devices_like_conftest(2), frame_duration_ms=20) as w:
        for dev, payload in flat:
            w.write(payload, device_index=dev)
    reader = LvxReader(tmp_path / "d.lvx")
    assert packages(reader) == flat and reader.frame_duration_ms == 20


def test_writer_keeps_slightly_late_packets_and_restarts_after_a_clock_reset(tmp_path):
    pk = make_packets(2, 6, seed=1, spacing_ns=20_000_000)  # 0, 20, 40, 60, 80, 100 ms
    late = make_packets(2, 1, seed=2, start_ns=PTP_T0 + 45_000_000).payloads()[0]
    reset = make_packets(2, 2, seed=3, start_ns=PTP_T0 - 10_000_000_000).payloads()
    order = [*pk.payloads()[:4], late, *pk.payloads()[4:], *reset]
    with LvxWriter(tmp_path / "c.lvx", [LvxDevice()]) as w:
        w.write_many(order)
    sizes = [len(f.batch.packets) for f in LvxReader(tmp_path / "c.lvx").frames()]
    # [0, 20, 40] | [60, late 45, 80] | [100] | [reset, reset + 1.9 ms]
    assert sizes == [3, 3, 1, 2]
    assert packages(LvxReader(tmp_path / "c.lvx")) == [(0, p) for p in order]


def test_writer_caps_the_packages_of_a_frame(tmp_path):
    imu = imu_packets(MAX_FRAME_PACKAGES + 10, period_ns=0)  # all stamped at one instant
    with LvxWriter(tmp_path / "m.lvx", [LvxDevice()]) as w:
        w.write_many(imu.rows)
    sizes = [len(f.batch.packets) for f in LvxReader(tmp_path / "m.lvx").frames()]
    assert sizes == [MAX_FRAME_PACKAGES, 10]


def test_writer_rejects_bad_datagrams_and_leaves_no_file(tmp_path):
    good = make_packets(2, 1).payloads()[0]
    bad_type = bytearray(good)
    bad_type[9] = 12
    cases = [
        (good[:10], PacketError, "shorter than the 18-byte Livox header"),
        (bytes(bad_type), PacketError, "unknown Livox data type 12"),
        (good[:-2], PacketError, "data type 2 needs a 1362-byte datagram, datagram 0 has 1360"),
    ]
    for payload, err, msg in cases:
        with pytest.raises(err, match=msg), LvxWriter(tmp_path / "x.lvx", [LvxDevice()]) as w:
            w.write(good)
            w.write(payload)
    with (
        pytest.raises(FormatError, match="device index must be 0 to 0, got 1"),
        LvxWriter(tmp_path / "x.lvx", [LvxDevice()]) as w,
    ):
        w.write(good, device_index=1)
    assert list(tmp_path.iterdir()) == []


def test_device_validation():
    with pytest.raises(FormatError, match="broadcast_code must be at most 15 ASCII"):
        LvxDevice("0123456789ABCDEF")
    with pytest.raises(FormatError, match="device_type must be 0 to 255"):
        LvxDevice(device_type=300)
    with pytest.raises(FormatError, match="device indices must be 0 to 1, each once"):
        LvxWriter("/nonexistent/x.lvx", [LvxDevice(device_index=0), LvxDevice(device_index=0)])
    with pytest.raises(FormatError, match="needs 1 to 255 devices, got 0"):
        LvxWriter("/nonexistent/x.lvx", [])
    assert len(LvxDevice("3WEDH7600101621", x=1.5).pack()) == 59
