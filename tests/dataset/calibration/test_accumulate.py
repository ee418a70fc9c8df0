"""Accumulating a station's MEMS points: static windows as they are, moving windows deskewed and
chained with KISS-ICP poses; stillness from the IMU and the odometry. Scored against the
simulator's truth (trajectory, scanner pose)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dataset.calibration.accumulate import (
    accumulate,
    collect,
    detect_still_windows,
    frames,
    is_still,
    pick_window,
    still_intervals,
    usable,
)
from dataset.calibration.config import AccumulateConfig
from dataset.errors import StationError
from dataset.tls import read_tls
from rig.capture import open_capture
from rig.geometry import interpolate_pose, invert, transform_points
from rig.livox import LidarPoints
from rig.recording import open_recording
from rig.sim import load_truth, read_trajectory
from tests.dataset.calibration.sim_fixture import calib_capture


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    return calib_capture(tmp_path_factory)


@pytest.fixture(scope="module")
def truth(capture):
    return load_truth(capture)


def _windows(truth):
    """The second station's exact still interval, and one second of driving just before it."""
    a, b = truth.stations[1].static_window_ns
    return {
        "still": (a + 100_000_000, b - 100_000_000),
        "moving": (a - 1_500_000_000, a - 500_000_000),
    }


@pytest.fixture(scope="module")
def windows(capture, truth):
    with open_recording(open_capture(capture).lidar_recording) as rec:
        return collect(rec, _windows(truth), AccumulateConfig())


def _distance_to_scan(capture, truth, points, t_ns) -> np.ndarray:
    """Distances of accumulated points (lidar frame at t_ns) to the true scan."""
    st = truth.stations[1]
    t, T_world_lidar = read_trajectory(capture / "truth" / truth.trajectory)
    i = int(np.clip(np.searchsorted(t, t_ns), 1, len(t) - 1))
    alpha = (t_ns - t[i - 1]) / (t[i] - t[i - 1])
    T = interpolate_pose(T_world_lidar[i - 1], T_world_lidar[i], alpha)
    scan = read_tls(capture / "tls" / f"{st.name}.las").points
    tls_in_lidar = transform_points(invert(T) @ np.array(st.T_world_tls), scan)
    d, _ = cKDTree(tls_in_lidar).query(points[::4])
    return d


def test_static_window_is_kept_as_it_is(windows):
    data = windows["still"]
    assert is_still(data, AccumulateConfig())
    acc = accumulate(data, AccumulateConfig())
    assert acc.method == "static" and acc.moved_m == 0.0
    assert acc.points.dtype == np.float64 and acc.points.shape == (len(data.points), 3)
    np.testing.assert_array_equal(acc.points, data.points.xyz.astype(np.float64))
    assert acc.n_sweeps == 8  # 0.8 s of 0.1 s frames


def test_moving_window_is_deskewed_with_odometry(capture, truth, windows):
    data = windows["moving"]
    assert not is_still(data, AccumulateConfig())
    acc = accumulate(data, AccumulateConfig())
    assert acc.method == "odometry"
    assert 0.5 < acc.moved_m < 5.0
    t0 = int(data.points.timestamp_ns.min())
    chained = np.median(_distance_to_scan(capture, truth, acc.points, t0))
    raw = np.median(_distance_to_scan(capture, truth, data.points.xyz.astype(np.float64), t0))
    # the plain pile-up smears the street along the drive; the chained one sits on the scan
    # about as well as a static window does (the scan's own spacing dominates)
    assert chained < 0.7 * raw
    still = windows["still"]
    static = np.median(_distance_to_scan(capture, truth, still.points.xyz.astype(np.float64),
                                         int(still.points.timestamp_ns.min())))  # fmt: skip
    assert chained < 1.5 * static


def test_forcing_the_motion_model(windows):
    forced = accumulate(windows["still"], AccumulateConfig(motion="odometry"))
    assert forced.method == "odometry" and forced.moved_m < 0.2
    plain = accumulate(windows["moving"], AccumulateConfig(motion="static"))
    assert plain.method == "static"


def test_detected_still_windows_lie_in_the_true_ones(capture, truth):
    with open_recording(open_capture(capture).lidar_recording) as rec:
        found = detect_still_windows(rec, AccumulateConfig())
    assert found
    true = [tuple(s.static_window_ns) for s in truth.stations]
    margin = 200_000_000
    for start, end in found:
        assert any(a - margin <= start and end <= b + margin for a, b in true), (start, end)
    picked = pick_window(tuple(truth.stations[0].static_window_ns), found, "ScanPos001")
    assert picked in found


def test_pick_window_without_overlap_is_an_error():
    with pytest.raises(StationError, match=r"no still interval .* overlaps its window"):
        pick_window((100, 200), [(300, 400)], "S1")


def test_empty_window_is_an_error(capture):
    with (
        open_recording(open_capture(capture).lidar_recording) as rec,
        pytest.raises(StationError, match="holds no LiDAR return in its window"),
    ):
        collect(rec, {"late": (1, 2)}, AccumulateConfig())


def _points(xyz, t, valid=None, tag=None) -> LidarPoints:
    n = len(t)
    return LidarPoints(
        np.asarray(xyz, np.float32), np.zeros(n, np.uint8),
        np.full(n, 0x10, np.uint8) if tag is None else np.asarray(tag, np.uint8),
        np.zeros(n, np.uint8), np.asarray(t, np.int64),
        np.ones(n, bool) if valid is None else np.asarray(valid, bool),
    )  # fmt: skip


def test_usable_drops_no_returns_short_ranges_and_noise():
    xyz = [[10, 0, 0], [0, 0, 0], [1, 0, 0], [20, 0, 0], [30, 0, 0], [2000, 0, 0]]
    tag = [0x10, 0x00, 0x10, 0x18, 0x11, 0x10]  # 0x18: intensity noise, 0x11: spatial noise
    p = _points(xyz, np.arange(6), valid=[1, 0, 1, 1, 1, 1], tag=tag)
    np.testing.assert_array_equal(usable(p, AccumulateConfig()), [1, 0, 0, 0, 0, 0])
    keep_noise = AccumulateConfig(drop_noise_tagged=False)
    np.testing.assert_array_equal(usable(p, keep_noise), [1, 0, 0, 1, 1, 0])


def test_frames_cut_by_time():
    t = np.array([0, 50, 99, 100, 250, 260]) * 1_000_000
    parts = frames(_points(np.ones((6, 3)) * 10, t[::-1]), 100_000_000)
    assert [len(p) for p in parts] == [3, 1, 2]
    assert all(np.all(np.diff(p.timestamp_ns) >= 0) for p in parts)


def test_still_intervals():
    t = np.arange(10) * 100
    still = np.array([1, 1, 1, 0, 1, 1, 1, 1, 0, 1], bool)
    assert still_intervals(t, still, 150) == [(0, 200), (400, 700)]
    assert still_intervals(t, still, 250) == [(400, 700)]
    assert still_intervals(t[:0], still[:0], 1) == []
