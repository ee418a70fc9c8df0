"""Frame <-> LiDAR time association: windows, maximum offset, clock offset sign, streaming."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rig import association as assoc
from rig.errors import SyncError
from rig.livox import LidarPoints

MS = 1_000_000


def _points(stamps) -> LidarPoints:
    """Points whose x coordinate encodes their stamp (in ms), so windows can be checked by value."""
    stamps = np.asarray(stamps, np.int64)
    n = len(stamps)
    xyz = np.zeros((n, 3), np.float32)
    xyz[:, 0] = stamps / MS
    return LidarPoints(
        xyz,
        np.zeros(n, np.uint8),
        np.zeros(n, np.uint8),
        np.zeros(n, np.uint8),
        stamps,
        np.ones(n, bool),
    )


def _brute_force(frames, points, before, after, max_offset, offset):
    """The definition, one frame at a time."""
    out = []
    for f in frames:
        t = f - offset
        inside = np.flatnonzero((points >= t - before) & (points < t + after))
        dt = points - t
        nearest = dt[np.argmin(np.abs(dt))] if len(points) else None
        out.append((inside, nearest))
    return out


def test_window_ranges_match_the_definition():
    rng = np.random.default_rng(0)
    points = np.sort(rng.integers(0, 1000 * MS, 5000))
    frames = rng.integers(-100 * MS, 1100 * MS, 200)
    result = assoc.associate(frames, points, 20 * MS, 3 * MS, clock_offset_ns=7 * MS)
    expected = _brute_force(frames, points, 10 * MS, 10 * MS, 3 * MS, 7 * MS)
    for i, (inside, nearest) in enumerate(expected):
        assert np.array_equal(np.arange(result.start[i], result.end[i]), inside)
        assert abs(result.nearest_dt_ns[i]) == abs(nearest)
        assert result.ok[i] == (abs(nearest) <= 3 * MS)
    assert np.array_equal(result.lidar_time_ns, frames - 7 * MS)
    assert np.array_equal(result.counts, result.end - result.start)
    assert len(result) == 200 and result.ok.any() and not result.ok.all()


def test_half_open_windows_share_no_point():
    points = np.arange(0, 100 * MS, MS)  # one point per ms
    frames = np.array([10, 20, 30]) * MS
    result = assoc.associate(frames, points, (5 * MS, 5 * MS), MS)
    assert result.start.tolist() == [5, 15, 25] and result.end.tolist() == [15, 25, 35]
    # An odd width: w // 2 before, the rest after.
    result = assoc.associate([10 * MS], points, 3, 0)
    assert (result.start[0], result.end[0]) == (10, 11)  # [t - 1, t + 2) holds only t
    assert result.nearest_dt_ns[0] == 0 and result.ok[0]


def test_clock_offset_sign():
    """The camera clock runs 250 ms ahead of the LiDAR's: a camera stamp of 1.25 s is LiDAR 1.0 s."""
    points = np.arange(900, 1100) * MS  # LiDAR data from 0.9 s to 1.1 s
    camera_stamp = [1250 * MS]
    right = assoc.associate(camera_stamp, points, 10 * MS, MS, clock_offset_ns=250 * MS)
    assert right.ok[0] and right.lidar_time_ns[0] == 1000 * MS
    assert points[right.start[0]] == 995 * MS and points[right.end[0] - 1] == 1004 * MS
    wrong = assoc.associate(camera_stamp, points, 10 * MS, MS, clock_offset_ns=-250 * MS)
    assert not wrong.ok[0] and wrong.counts[0] == 0
    none = assoc.associate(camera_stamp, points, 10 * MS, MS)
    assert not none.ok[0] and none.nearest_dt_ns[0] == -151 * MS  # the last point, 151 ms early


def test_frames_outside_the_lidar_span_and_gaps():
    points = np.r_[np.arange(100, 200), np.arange(300, 400)] * MS  # a 100 ms gap in the middle
    frames = np.array([50, 100, 150, 250, 399, 450]) * MS
    result = assoc.associate(frames, points, 20 * MS, 5 * MS)
    assert result.ok.tolist() == [False, True, True, False, True, False]
    assert result.missing.tolist() == [0, 3, 5]
    assert result.counts.tolist() == [0, 10, 20, 0, 11, 0]
    assert result.nearest_dt_ns.tolist() == [50 * MS, 0, 0, 50 * MS, 0, -51 * MS]
    # The recording spans the windows of 150 and 250 (in the gap: covered, yet not ok); the
    # windows of 100 and 399 stick out of its ends.
    assert result.covered.tolist() == [False, False, True, True, False, False]


def test_no_points_at_all():
    result = assoc.associate([1, 2, 3], np.zeros(0, np.int64), 10, 5)
    assert not result.ok.any() and np.isnan(result.nearest_dt_ns).all()
    assert result.counts.tolist() == [0, 0, 0] and not result.covered.any()
    assert len(assoc.associate([], np.arange(10), 10, 5)) == 0


def test_points_helper_selects_the_window():
    points = _points(np.arange(0, 50) * MS)
    result = assoc.associate([20 * MS], points.timestamp_ns, 4 * MS, MS)
    assert result.points(0, points).xyz[:, 0].tolist() == [18.0, 19.0, 20.0, 21.0]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"point_stamps_ns": np.array([1, 3, 2])}, r"must be sorted: point 2 \(2\) comes after 3"),
        ({"point_stamps_ns": np.array([1.0, 2.0])}, "point_stamps_ns: expected a 1-D integer"),
        ({"frame_stamps_ns": np.zeros((2, 2), np.int64)}, "frame_stamps_ns: expected a 1-D"),
        ({"window_ns": 0}, "expected a non-empty window"),
        ({"window_ns": (-5, 10)}, "expected a non-empty window"),
        ({"window_ns": (1, 2, 3)}, r"expected a width or \(before, after\)"),
        ({"max_offset_ns": -1}, "max_offset_ns must be >= 0"),
    ],
)
def test_bad_input(kwargs, message):
    args = {
        "frame_stamps_ns": np.array([5]),
        "point_stamps_ns": np.arange(10),
        "window_ns": 4,
        "max_offset_ns": 1,
    }
    with pytest.raises(SyncError, match=message):
        assoc.associate(**{**args, **kwargs})


# --- streaming ----------------------------------------------------------------------------------


def _chunks(stamps: np.ndarray, cuts: np.ndarray, shuffle_inside: bool, rng) -> list[LidarPoints]:
    parts = np.split(stamps, cuts)
    if shuffle_inside:
        parts = [rng.permutation(p) for p in parts]
    return [_points(p) for p in parts]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_stream_matches_the_array_form(seed):
    rng = np.random.default_rng(seed)
    stamps = np.sort(rng.integers(0, 2000 * MS, 8000))
    stamps = stamps[(stamps < 700 * MS) | (stamps > 900 * MS)]  # a gap
    frames = np.sort(rng.integers(-200 * MS, 2200 * MS, 150))
    cuts = np.sort(rng.choice(np.arange(1, len(stamps)), size=40, replace=False))
    chunks = _chunks(stamps, cuts, shuffle_inside=True, rng=rng)
    window, max_offset, offset = (8 * MS, 12 * MS), 4 * MS, -30 * MS
    batch = assoc.associate(frames, stamps, window, max_offset, offset)
    streamed = list(assoc.associate_stream(frames, chunks, window, max_offset, offset))
    assert [f.index for f in streamed] == list(range(len(frames)))
    for i, fp in enumerate(streamed):
        assert fp.timestamp_ns == frames[i] and fp.lidar_time_ns == batch.lidar_time_ns[i]
        assert np.array_equal(fp.points.timestamp_ns, stamps[batch.start[i] : batch.end[i]])
        assert fp.ok == batch.ok[i] and fp.covered == batch.covered[i]
        assert fp.nearest_dt_ns == batch.nearest_dt_ns[i]


def test_stream_stops_reading_after_the_last_window():
    """Frames in the first second of a 10 s stream: later chunks are never pulled."""
    seen = []

    def chunks():
        for k in range(1000):  # 1000 chunks of 10 ms, 100 points each
            seen.append(k)
            yield _points(k * 10 * MS + np.arange(100) * 100_000)

    frames = np.arange(100, 1000, 33) * MS
    for fp in assoc.associate_stream(frames, chunks(), 20 * MS, MS):
        assert fp.ok and len(fp.points) == 200
    assert max(seen) < 105


def test_stream_rejects_out_of_order_chunks_and_frames():
    chunks = [_points([10, 20, 30]), _points([25, 40])]
    with pytest.raises(SyncError, match="chunks out of time order: a chunk starts at 25 ns"):
        list(assoc.associate_stream([100], chunks, 10, 5))
    with pytest.raises(SyncError, match="frame_stamps_ns must be sorted"):
        list(assoc.associate_stream([5, 3], chunks, 10, 5))


def test_stream_with_no_points_reports_every_frame():
    out = list(assoc.associate_stream([1, 2], iter([]), 10, 5))
    assert [f.ok for f in out] == [False, False]
    assert all(np.isnan(f.nearest_dt_ns) and len(f.points) == 0 for f in out)


# --- over a recording ---------------------------------------------------------------------------


def _write_lvx(path, n_packets: int, t0_ns: int) -> LidarPoints:
    """A real LVX file of data-type-2 packets (96 samples, 4160 ns apart) with every 7th slot a
    no-return; returns the points as they should decode."""
    from rig import livox
    from rig.recording import LvxDevice, LvxWriter

    info = livox.DATA_TYPES[2]
    n = n_packets * info.samples
    idx = np.arange(n)
    xyz = np.c_[5.0 + (idx % 1000) * 0.001, np.zeros(n), np.zeros(n)]
    xyz[idx % 7 == 0] = 0.0
    samples = livox.cartesian_samples(2, xyz, np.full(n, 10, np.uint8), np.zeros(n, np.uint8))
    packet_stamps = (
        t0_ns + np.arange(n_packets, dtype=np.int64) * info.samples * info.point_interval_ns
    )
    rows = livox.encode_packets(2, samples, packet_stamps.astype(np.uint64))
    with LvxWriter(path, [LvxDevice(broadcast_code="3WEDH7600101621")]) as writer:
        writer.write_many(rows)
    stamps = np.repeat(packet_stamps, info.samples) + np.tile(
        np.arange(info.samples) * info.point_interval_ns, n_packets
    )
    return LidarPoints(
        xyz.astype(np.float32),
        np.full(n, 10, np.uint8),
        np.zeros(n, np.uint8),
        np.zeros(n, np.uint8),
        stamps,
        idx % 7 != 0,
    )


def test_points_for_frames_over_a_recording(tmp_path):
    from rig.recording import open_recording

    path = tmp_path / "rig.lvx"
    t0 = 5_000_000_000
    truth = _write_lvx(path, n_packets=600, t0_ns=t0)  # ~0.24 s of data
    valid = truth.select(truth.valid)
    camera_offset = 2 * MS  # the camera clock runs 2 ms ahead
    frames = t0 + camera_offset + np.array([-50, 0, 40, 100, 200, 300]) * MS
    with open_recording(path) as rec:
        out = list(
            assoc.points_for_frames(rec, frames, 10 * MS, MS, camera_offset, sweep_ns=20 * MS)
        )
    batch = assoc.associate(frames, valid.timestamp_ns, 10 * MS, MS, camera_offset)
    assert [f.ok for f in out] == batch.ok.tolist() == [False, True, True, True, True, False]
    for i, fp in enumerate(out):
        expected = batch.points(i, valid)
        assert np.array_equal(fp.points.timestamp_ns, expected.timestamp_ns)
        assert np.allclose(fp.points.xyz, expected.xyz, atol=1e-6)  # mm on the wire
        assert fp.points.valid.all()
    assert len(out[2].points) > 2000  # 10 ms of 4160 ns slots, 6 in 7 with a return
    with open_recording(path) as rec:
        everything = list(
            assoc.points_for_frames(rec, frames[2:3], 10 * MS, MS, camera_offset, valid_only=False)
        )
    assert (~everything[0].points.valid).sum() > 0


REAL_PCAP = Path(__file__).resolve().parents[2].parent / "shared/data/livox_tele15_small.pcap"


@pytest.mark.skipif(not REAL_PCAP.exists(), reason=f"real capture not found at {REAL_PCAP}")
def test_real_capture_frames_at_30_hz():
    """A 30 Hz camera over the real 0.369 s Tele-15 capture: frames inside the capture get
    ~10 ms of returns, frames past its ends are reported, and stream == array form."""
    from rig.recording import open_recording

    first, last = 1726588075299964555, 1726588075669376635 + 96 * 4160  # point stamps' span
    frames = first - 40 * MS + np.arange(15) * 33_333_333  # starts before, ends after the capture
    with open_recording(REAL_PCAP) as rec:
        streamed = list(assoc.points_for_frames(rec, frames, 10 * MS, 2 * MS))
    with open_recording(REAL_PCAP) as rec:
        chunks = [b.points.select(b.points.valid) for b in rec.chunks()]
    every = LidarPoints.concat(chunks)
    every = every.select(np.argsort(every.timestamp_ns, kind="stable"))
    batch = assoc.associate(frames, every.timestamp_ns, 10 * MS, 2 * MS)
    inside = (frames - 5 * MS >= first) & (frames + 5 * MS <= last)
    assert inside.sum() >= 9
    assert [f.ok for f in streamed] == batch.ok.tolist()
    assert (
        batch.ok[inside].all()
        and not batch.ok[(frames < first - 2 * MS) | (frames > last + 2 * MS)].any()
    )
    assert batch.covered.tolist() == inside.tolist()
    for i, fp in enumerate(streamed):
        assert np.array_equal(
            fp.points.timestamp_ns, every.timestamp_ns[batch.start[i] : batch.end[i]]
        )
    # 240 k points/s: a 10 ms window holds ~2400 returns.
    assert all(2300 <= batch.counts[i] <= 2500 for i in np.flatnonzero(inside))
