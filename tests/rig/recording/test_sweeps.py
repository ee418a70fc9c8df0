"""Recording.sweeps: fixed windows across chunks, late samples, clock resets and PPS wrap-around."""

from __future__ import annotations

import numpy as np
import pytest

from rig.errors import FormatError
from rig.livox import ImuSamples, LidarPoints
from rig.recording import PcapReader, Recording, open_recording, summarize
from tests.conftest import PTP_T0, make_packets, tele15_stream, write
from tests.rig.recording.conftest import all_points, pcap_of


@pytest.mark.parametrize("block_size", [30_000, 1 << 20])
def test_sweeps_cut_fixed_windows_across_chunks(tmp_path, block_size):
    stream = tele15_stream(1000, seed=3)  # ~0.4 s
    path = write(tmp_path, "s.pcap", pcap_of(stream.payloads))
    rec = Recording(path, PcapReader(path, block_size=block_size))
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
    rec = Recording(path, PcapReader(path, block_size=30_000))
    sweeps = list(rec.sweeps(20_000_000))
    assert rec.stats.late_points == 96
    assert sweeps[-1].start_ns == PTP_T0 - 30_000_000_000
    assert len(sweeps[-1].points) == 5 * 96
    assert sum(len(s.points) for s in sweeps) == 305 * 96


def test_sweep_duration_must_be_positive(tmp_path):
    path = write(tmp_path, "a.pcap", pcap_of(make_packets(2, 1).payloads()))
    with pytest.raises(FormatError, match="sweep duration must be > 0 ns, got 0"):
        list(open_recording(path).sweeps(0))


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
