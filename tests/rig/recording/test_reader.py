"""Recording's passes (chunks, frames) and the counts of each pass, and the real capture's
measured facts through the whole reading path."""

from __future__ import annotations

import struct

import numpy as np

from rig.livox import ImuSamples, LidarPoints
from rig.recording import LvxDevice, LvxWriter, PcapReader, Recording, open_recording
from tests import conftest as fx
from tests.rig.recording.conftest import pcap_of


def test_chunks_keep_file_order_across_blocks(tmp_path):
    stream = fx.tele15_stream(300, seed=1)
    path = fx.write(tmp_path, "c.pcap", pcap_of(stream.payloads))
    rec = Recording(path, PcapReader(path, block_size=50_000))
    batches = list(rec.chunks())
    assert len(batches) > 5
    stamps = np.concatenate([b.packets["timestamp_ns"] for b in batches])
    np.testing.assert_array_equal(stamps, stream.stamps_ns)
    pts = LidarPoints.concat([b.points for b in batches])
    np.testing.assert_array_equal(pts.timestamp_ns, stream.points.timestamp_ns)


def test_pcap_frames_are_the_lvx_writer_frames(tmp_path):
    stream = fx.tele15_stream(700, seed=2)  # 280 ms
    pcap = fx.write(tmp_path, "f.pcap", pcap_of(stream.payloads))
    with LvxWriter(tmp_path / "f.lvx", [LvxDevice()]) as w:
        w.write_many(stream.payloads)
    rec = Recording(pcap, PcapReader(pcap, block_size=100_000))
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


def test_stats_count_skipped_and_bad_traffic(tmp_path):
    good = fx.make_packets(2, 3).payloads()
    bad = bytearray(good[1])
    bad[0] = 4  # wrong version: in auto mode it does not look like Livox at all
    short = good[2][:100]  # Livox-looking but cut short: a bad packet
    frames = [fx.udp_frame(good[0]), fx.udp_frame(bytes(bad)), fx.udp_frame(short),
              fx.udp_frame(good[2], protocol=6)]  # fmt: skip
    path = fx.write(tmp_path, "b.pcap", fx.pcap_file([(fx.PTP_T0, f) for f in frames]))
    rec = open_recording(path, strict=False)
    assert sum(len(b.packets) for b in rec.chunks()) == 1
    assert rec.stats.skipped == {"non_livox": 1, "non_udp": 1}
    assert rec.stats.bad == {"length": 1}
    rec = open_recording(path, strict=False, port=56001)
    list(rec.chunks())
    assert rec.stats.bad == {"version": 1, "length": 1}


def test_lvx_stats_in_lenient_mode(tmp_path):
    pk = fx.make_packets(2, 2).payloads()
    data = bytearray(fx.lvx_file([[(0, pk[0])], [(0, pk[1])]]))
    struct.pack_into("<Q", data, 24 + 5 + 59 + 24 + 1363 + 16, 5)  # frame 1 index 5
    rec = open_recording(fx.write(tmp_path, "i.lvx", bytes(data)), strict=False)
    assert sum(len(b.packets) for b in rec.chunks()) == 2
    assert rec.stats.bad == {"frame_index": 1}


@fx.requires_real_capture
def test_real_capture_oracles_through_open_recording():
    with open_recording(fx.REAL_CAPTURE) as rec:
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


@fx.requires_real_capture
def test_real_capture_sweeps_and_frames():
    rec = open_recording(fx.REAL_CAPTURE)
    sweeps = list(rec.sweeps(100_000_000))
    assert len(sweeps) == 4 and sum(len(s.points) for s in sweeps) == 88_896
    assert sum(len(s.imu) for s in sweeps) == 74
    frames = list(rec.frames())
    assert sum(len(f.batch.packets) for f in frames) == 1000 and len(frames) == 8
