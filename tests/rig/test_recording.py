"""open_recording (reader chosen by magic bytes), chunks / frames / sweeps, stats, and the real
capture's measured facts through the whole reading path."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from rig.errors import FormatError
from rig.livox import ImuSamples, LidarPoints
from rig.lvx import LvxDevice, LvxWriter
from rig.pcap import PcapReader
from rig.recording import Recording, open_recording, summarize
from tests.conftest import (
    PTP_T0,
    REAL_CAPTURE,
    lvx_file,
    make_packets,
    pcap_file,
    pcapng_file,
    requires_real_capture,
    tele15_stream,
    udp_frame,
    write,
)


def pcap_of(payloads, stamps=None):
    stamps = stamps if stamps is not None else [PTP_T0 + i for i in range(len(payloads))]
    return pcap_file([(int(t), udp_frame(p)) for t, p in zip(stamps, payloads)])


def all_points(rec: Recording) -> LidarPoints:
    return LidarPoints.concat([b.points for b in rec.chunks()])


def test_reader_is_chosen_by_magic_not_suffix(tmp_path):
    stream = tele15_stream(20)
    lvx = write(tmp_path, "looks_like.pcap", lvx_file([[(0, p) for p in stream.payloads]]))
    pcap = write(tmp_path, "looks_like.lvx", pcap_of(stream.payloads))
    ng = write(
        tmp_path, "capture.pcap", pcapng_file([(PTP_T0, udp_frame(p)) for p in stream.payloads])
    )
    counts = []
    for path, fmt in ((lvx, "lvx"), (pcap, "pcap"), (ng, "pcapng")):
        with open_recording(path) as rec:
            assert rec.format == fmt
            counts.append(sum(len(b.packets) for b in rec.chunks()))
    assert counts == [len(stream.payloads)] * 3


@pytest.mark.parametrize("data", [b"", b"PK\x03\x04 not a capture", b"LASF" + bytes(100)])
def test_unknown_files_are_refused(tmp_path, data):
    path = write(tmp_path, "x.bin", data)
    with pytest.raises(FormatError, match=r"expected a pcap, pcapng or LVX file, got 'x.bin'"):
        open_recording(path)


def test_missing_file():
    with pytest.raises(FileNotFoundError):
        open_recording("/nonexistent/file.pcap")


def test_lvx_metadata(tmp_path):
    path = write(tmp_path, "a.lvx", lvx_file([[(0, make_packets(2, 1).payloads()[0])]], devices=2))
    with open_recording(path) as rec:
        assert rec.version == "1.1.0.0" and len(rec.devices) == 2
        assert rec.devices[1].broadcast_code == "SN0000000000001"


def test_chunks_keep_file_order_across_blocks(tmp_path):
    stream = tele15_stream(300, seed=1)
    path = write(tmp_path, "c.pcap", pcap_of(stream.payloads))
    rec = Recording(path, PcapReader(path, block_size=50_000), "pcap")
    batches = list(rec.chunks())
    assert len(batches) > 5
    stamps = np.concatenate([b.packets["timestamp_ns"] for b in batches])
    np.testing.assert_array_equal(stamps, stream.stamps_ns)
    pts = LidarPoints.concat([b.points for b in batches])
    np.testing.assert_array_equal(pts.timestamp_ns, stream.points.timestamp_ns)


def test_pcap_frames_are_the_lvx_writer_frames(tmp_path):
    stream = tele15_stream(700, seed=2)  # 280 ms
    pcap = write(tmp_path, "f.pcap", pcap_of(stream.payloads))
    with LvxWriter(tmp_path / "f.lvx", [LvxDevice()]) as w:
        w.write_many(stream.payloads)
    rec = Recording(pcap, PcapReader(pcap, block_size=100_000), "pcap")
    pf = list(rec.frames())
    lf = list(open_recording(tmp_path / "f.lvx").frames())
    assert [f.index for f in pf] == list(range(len(pf))) == [f.index for f in lf]
    assert [len(f.batch.packets) for f in pf] == [len(f.batch.packets) for f in lf]
    assert len(pf) == 6
    for a, b in zip(pf, lf):
        np.testing.assert_array_equal(a.batch.points.xyz, b.batch.points.xyz)
        np.testing.assert_array_equal(a.batch.imu.timestamp_ns, b.batch.imu.timestamp_ns)
        t = a.batch.packets["timestamp_ns"]
        assert t.max() - t.min() < 50_000_000 + 5_000_000


@pytest.mark.parametrize("block_size", [30_000, 1 << 20])
def test_sweeps_cut_fixed_windows_across_chunks(tmp_path, block_size):
    stream = tele15_stream(1000, seed=3)  # ~0.4 s
    path = write(tmp_path, "s.pcap", pcap_of(stream.payloads))
    rec = Recording(path, PcapReader(path, block_size=block_size), "pcap")
    d = 100_000_000
    start = PTP_T0 - 30_000_000
    sweeps = list(rec.sweeps(d, start_ns=start))
    assert [s.start_ns for s in sweeps] == [start + k * d for k in range(len(sweeps))]
    for s in sweeps:
        assert s.end_ns == s.start_ns + d
        assert ((s.points.timestamp_ns >= s.start_ns) & (s.points.timestamp_ns < s.end_ns)).all()
        assert ((s.imu.timestamp_ns >= s.start_ns) & (s.imu.timestamp_ns < s.end_ns)).all()
    pts = LidarPoints.concat([s.points for s in sweeps])
    np.testing.assert_array_equal(pts.timestamp_ns, stream.points.timestamp_ns)
    np.testing.assert_array_equal(pts.xyz[pts.valid], all_points(rec).xyz[pts.valid])
    imu = ImuSamples.concat([s.imu for s in sweeps])
    np.testing.assert_array_equal(imu.timestamp_ns, stream.imu.stamps_ns)
    assert rec.stats.late_points == 0


def test_sweeps_default_origin_and_gaps(tmp_path):
    a = make_packets(2, 10, seed=1, start_ns=PTP_T0)
    b = make_packets(2, 10, seed=2, start_ns=PTP_T0 + 2_000_000_000)  # 2 s later
    path = write(tmp_path, "g.pcap", pcap_of(a.payloads() + b.payloads()))
    sweeps = list(open_recording(path).sweeps(10_000_000))
    assert sweeps[0].start_ns == PTP_T0
    assert sweeps[1].start_ns == PTP_T0 + 200 * 10_000_000  # empty windows are skipped
    assert sum(len(s.points) for s in sweeps) == 20 * 96


def test_sweeps_count_late_points_and_restart_after_a_clock_reset(tmp_path):
    a = make_packets(2, 300, seed=1, start_ns=PTP_T0)  # 120 ms
    late = make_packets(2, 1, seed=2, start_ns=PTP_T0 + 1_000_000)  # 1 ms, arrives last
    reset = make_packets(2, 5, seed=3, start_ns=PTP_T0 - 30_000_000_000)
    path = write(tmp_path, "l.pcap", pcap_of(a.payloads() + late.payloads() + reset.payloads()))
    # Small blocks: window 0 is complete (and emitted) long before the late packet arrives.
    rec = Recording(path, PcapReader(path, block_size=30_000), "pcap")
    sweeps = list(rec.sweeps(20_000_000))
    assert rec.stats.late_points == 96
    assert sweeps[-1].start_ns == PTP_T0 - 30_000_000_000
    assert len(sweeps[-1].points) == 5 * 96
    assert sum(len(s.points) for s in sweeps) == 305 * 96


def test_sweep_duration_must_be_positive(tmp_path):
    path = write(tmp_path, "a.pcap", pcap_of(make_packets(2, 1).payloads()))
    with pytest.raises(FormatError, match="sweep duration must be > 0 ns, got 0"):
        list(open_recording(path).sweeps(0))


def test_stats_count_skipped_and_bad_traffic(tmp_path):
    good = make_packets(2, 3).payloads()
    bad = bytearray(good[1])
    bad[0] = 4  # wrong version: in auto mode it does not look like Livox at all
    short = good[2][:100]  # Livox-looking but cut short: a bad packet
    frames = [udp_frame(good[0]), udp_frame(bytes(bad)), udp_frame(short),
              udp_frame(good[2], protocol=6)]  # fmt: skip
    path = write(tmp_path, "b.pcap", pcap_file([(PTP_T0, f) for f in frames]))
    rec = open_recording(path, strict=False)
    assert sum(len(b.packets) for b in rec.chunks()) == 1
    assert rec.stats.skipped == {"non_livox": 1, "non_udp": 1}
    assert rec.stats.bad == {"length": 1}
    rec = open_recording(path, strict=False, port=56001)
    list(rec.chunks())
    assert rec.stats.bad == {"version": 1, "length": 1}


def test_lvx_stats_in_lenient_mode(tmp_path):
    pk = make_packets(2, 2).payloads()
    data = bytearray(lvx_file([[(0, pk[0])], [(0, pk[1])]]))
    struct.pack_into("<Q", data, 24 + 5 + 59 + 24 + 1363 + 16, 5)  # frame 1 index 5
    rec = open_recording(write(tmp_path, "i.lvx", bytes(data)), strict=False)
    assert sum(len(b.packets) for b in rec.chunks()) == 2
    assert rec.stats.bad == {"frame_index": 1}


# --- the real capture ----------------------------------------------------------------------------


@requires_real_capture
def test_real_capture_oracles_through_open_recording():
    with open_recording(REAL_CAPTURE) as rec:
        assert rec.format == "pcap"
        batches = list(rec.chunks())
    pk = np.concatenate([b.packets for b in batches])
    pts = LidarPoints.concat([b.points for b in batches])
    imu = ImuSamples.concat([b.imu for b in batches])
    point_pk = pk[pk["data_type"] == 2]
    assert len(pk) == 1000 and len(point_pk) == 926 and (pk["data_type"] == 6).sum() == 74
    assert set(pk["data_type"].tolist()) == {2, 6}
    assert (pk["slot"] == 1).all() and (pk["id"] == 1).all()
    assert (pk["timestamp_type"] == 1).all() and (pk["status"] == 0x40006840).all()
    assert len(pts) == 926 * 96 == 88_896 and int((~pts.valid).sum()) == 52
    real = pts.select(pts.valid)
    assert len(real) == 88_844
    assert round(float(real.xyz[:, 0].min()), 3) == 15.774
    assert round(float(real.xyz[:, 0].max()), 3) == 28.863
    assert int((real.tag == 0x10).sum()) == 88_580 and int((real.tag == 0x18).sum()) == 264
    assert point_pk["timestamp_ns"][0] == 1726588075299964555
    assert point_pk["timestamp_ns"][-1] == 1726588075669376635
    gaps = np.diff(point_pk["timestamp_ns"])
    assert (np.median(gaps), gaps.min(), gaps.max()) == (399_360, 397_880, 400_840)
    assert imu.timestamp_ns[0] == 1726588075301351415
    np.testing.assert_allclose(imu.gyro[0], [0.0010, -0.0029, 0.0010], atol=6e-5)
    np.testing.assert_allclose(imu.acc[0], [-0.073, -0.011, 0.992], atol=6e-4)
    assert rec.stats.skipped == {} and rec.stats.bad == {}


@requires_real_capture
def test_real_capture_summary():
    s = summarize(open_recording(REAL_CAPTURE))
    assert (s["point_packets"], s["imu_packets"], s["points"], s["zero_points"]) == (
        926,
        74,
        88_844,
        52,
    )
    assert s["tags"] == {"0x10": 88_580, "0x18": 264}
    assert s["data_types"] == {"2": 926, "6": 74}
    # The README's FoV: azimuth -7.28 .. +7.27 deg, elevation -8.07 .. +8.08 deg.
    assert [round(v, 2) for v in s["fov_deg"]["azimuth"]] == [-7.28, 7.27]
    assert [round(v, 2) for v in s["fov_deg"]["elevation"]] == [-8.07, 8.08]


@requires_real_capture
def test_real_capture_sweeps_and_frames():
    rec = open_recording(REAL_CAPTURE)
    sweeps = list(rec.sweeps(100_000_000))
    assert len(sweeps) == 4 and sum(len(s.points) for s in sweeps) == 88_896
    assert sum(len(s.imu) for s in sweeps) == 74
    frames = list(rec.frames())
    assert sum(len(f.batch.packets) for f in frames) == 1000 and len(frames) == 8


def test_sweeps_and_summary_follow_pps_wrap_around(tmp_path):
    # Timestamp type 4 counts ns since the last PPS edge: the stamps fall back by ~1 s every
    # second. Nothing may be dropped as late, and the summary's duration is the forward time.
    n = 3000  # 1.2 s of point packets, so the clock wraps once
    true_ns = 700_000_000 + np.arange(n, dtype=np.int64) * 399_360
    pk = make_packets(
        2, n, raw_stamps=(true_ns % 1_000_000_000).astype(np.uint64), timestamp_type=4
    )
    path = write(tmp_path, "pps.pcap", pcap_of(pk.payloads(), PTP_T0 + true_ns))
    with open_recording(path) as rec:
        sweeps = list(rec.sweeps(100_000_000))
        assert (rec.stats.late_points, sum(len(s.points) for s in sweeps)) == (0, n * 96)
        s = summarize(rec)
    assert s["time_jumps_back"] == 1
    assert s["packet_spacing_ns"]["min"] == s["packet_spacing_ns"]["max"] == 399_360
    wrapped = int(true_ns[-1] - true_ns[0]) - 399_360  # the step across the wrap is not counted
    assert s["duration_s"] == wrapped / 1e9


def test_summary_extents_and_mean_do_not_depend_on_chunking(tmp_path):
    stream = tele15_stream(300, seed=3)
    path = write(tmp_path, "s.pcap", pcap_of(stream.payloads, stream.stamps_ns))
    whole = summarize(open_recording(path))
    small = summarize(Recording(path, PcapReader(path, block_size=20_000), "pcap"))
    assert whole["mean_xyz"] == small["mean_xyz"]
    pts = all_points(open_recording(path))
    xyz = pts.xyz[pts.valid]
    for i, axis in enumerate("xyz"):
        assert whole["extent_m"][axis] == [float(xyz[:, i].min()), float(xyz[:, i].max())]
