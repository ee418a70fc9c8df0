"""The sensors agree with each other: the camera's true depth with the Tele-15's points through
T_cam_lidar and the intrinsics, the TLS scan with the Tele-15 through T_lidar_tls."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from rig.camera import project
from rig.capture import open_capture
from rig.geometry import transform_points
from rig.sim import read_depth, read_trajectory


def _bilinear_smooth(depth: np.ndarray, uv: np.ndarray):
    """Depth at sub-pixel uv where the four neighbours lie on one smooth surface (within 2 %)."""
    x0 = np.floor(uv[:, 0]).astype(int)
    y0 = np.floor(uv[:, 1]).astype(int)
    h, w = depth.shape
    ok = (x0 >= 0) & (y0 >= 0) & (x0 + 1 < w) & (y0 + 1 < h)
    x0, y0, uv = x0[ok], y0[ok], uv[ok]
    q = np.stack([depth[y0, x0], depth[y0, x0 + 1], depth[y0 + 1, x0], depth[y0 + 1, x0 + 1]], 1)
    smooth = (q.min(1) > 0) & (q.max(1) < 1.02 * q.min(1))
    fx, fy = uv[:, 0] - x0, uv[:, 1] - y0
    d = (q[:, 0] * (1 - fx) + q[:, 1] * fx) * (1 - fy) + (q[:, 2] * (1 - fx) + q[:, 3] * fx) * fy
    idx = np.flatnonzero(ok)[smooth]
    return idx, d[smooth]


def test_true_depth_agrees_with_the_projected_tele15_points(sim_capture, sim_truth, sim_points):
    cap = open_capture(sim_capture)
    K = cap.intrinsics
    T_cl = np.array(sim_truth.T_cam_lidar)
    checked = 0
    for frame in sim_truth.frames:
        depth = read_depth(sim_capture / "truth", frame.stem)
        assert depth.shape == (K.height, K.width) and depth.dtype == np.float32
        near = np.abs(sim_points.timestamp_ns - frame.lidar_time_ns) < 50_000_000
        pc = transform_points(T_cl, sim_points.xyz[near].astype(np.float64))
        uv = project(K, pc).uv
        fin = np.flatnonzero(np.isfinite(uv).all(1))
        idx, d = _bilinear_smooth(depth, uv[fin])
        z = pc[fin[idx], 2]
        rel = np.abs(d - z) / z
        assert len(rel) > 1000
        assert np.median(rel) < 0.01, frame.stem
        checked += 1
    assert checked == len(sim_truth.frames) > 0


def test_the_tele15_field_of_view_sits_near_the_image_centre(sim_capture, sim_truth, sim_points):
    cap = open_capture(sim_capture)
    K = cap.intrinsics
    pc = transform_points(
        np.array(sim_truth.T_cam_lidar), sim_points.xyz[:200000].astype(np.float64)
    )
    uv = project(K, pc).uv
    uv = uv[np.isfinite(uv).all(1)]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < K.width) & (uv[:, 1] >= 0) & (uv[:, 1] < K.height)
    assert inside.mean() > 0.99
    width = np.ptp(uv[:, 0]) / K.width
    height = np.ptp(uv[:, 1]) / K.height
    assert 0.3 < width < 0.42 and 0.48 < height < 0.65  # ~35 % x ~55 % of the image
    centre = np.median(uv, axis=0) / [K.width, K.height]
    assert np.all(np.abs(centre - 0.5) < 0.1)


def test_tls_points_land_on_the_tele15_points(sim_capture, sim_truth, sim_points):
    import laspy

    for st in sim_truth.stations:
        las = laspy.read(sim_capture / "tls" / f"{st.name}.las")
        tls = transform_points(np.array(st.T_lidar_tls), np.stack([las.x, las.y, las.z], 1))
        lo, hi = st.static_window_ns
        sel = (sim_points.timestamp_ns >= lo) & (sim_points.timestamp_ns <= hi)
        lidar = sim_points.xyz[sel].astype(np.float64)
        r = np.linalg.norm(tls, axis=1)
        az = np.degrees(np.arctan2(tls[:, 1], tls[:, 0]))
        el = np.degrees(np.arcsin(tls[:, 2] / np.maximum(r, 1e-9)))
        cone = (tls[:, 0] > 0) & (np.abs(az) < 6) & (np.abs(el) < 7) & (r > 5) & (r < 40)
        assert cone.sum() > 100
        dist, _ = cKDTree(lidar).query(tls[cone])
        # both clouds are noisy (2 cm and 5 mm): the median gap is about the Tele-15's noise
        assert np.median(dist) < 0.035, st.name


def test_truth_trajectory_holds_still_at_the_stations(sim_capture, sim_truth):
    t, T = read_trajectory(sim_capture / "truth" / "trajectory.csv")
    assert np.all(np.diff(t) == 10_000_000)
    for st in sim_truth.stations:
        lo, hi = st.static_window_ns
        sel = (t >= lo) & (t <= hi)
        assert sel.sum() > 5
        assert np.abs(T[sel] - np.array(st.T_world_lidar)).max() < 1e-5


def test_moving_cars_are_marked_in_the_station_frames(sim_capture, sim_truth):
    import cv2

    seen = 0
    for f in sim_truth.frames:
        mask = cv2.imread(str(sim_capture / "truth" / f.moving), cv2.IMREAD_UNCHANGED)
        ids = sorted(set(np.unique(mask).tolist()) - {0})
        names = {m.name: i + 1 for i, m in enumerate(sim_truth.movers)}
        assert ids == sorted(names[n] for n in f.moving_objects)
        seen += bool(ids)
    assert seen > 0, "a car drives through the view while the vehicle stands at a station"


def test_imu_follows_the_trajectory(sim_capture, sim_truth):
    """Gyro z integrates to the LiDAR's yaw change; at the stations the IMU reads gravity only."""
    from scipy.spatial.transform import Rotation

    from rig.livox import ImuSamples
    from rig.recording import open_recording

    with open_recording(sim_capture / "lidar" / "tele15.pcap") as rec:
        imu = ImuSamples.concat([b.imu for b in rec.chunks()])
    steps = np.diff(imu.timestamp_ns)
    assert np.median(steps) == pytest.approx(5e6, rel=0.01)
    for st in sim_truth.stations:
        lo, hi = st.static_window_ns
        sel = (imu.timestamp_ns >= lo) & (imu.timestamp_ns <= hi)
        assert np.linalg.norm(imu.acc[sel].mean(0)) == pytest.approx(1.0, abs=0.02)
        assert np.abs(imu.gyro[sel].mean(0)).max() < 0.01  # bias only
    t, T = read_trajectory(sim_capture / "truth" / "trajectory.csv")
    a, b = sim_truth.stations[0].static_window_ns[1], sim_truth.stations[1].static_window_ns[0]
    sel = (imu.timestamp_ns >= a) & (imu.timestamp_ns <= b)
    still = (imu.timestamp_ns >= sim_truth.stations[0].static_window_ns[0]) & (
        imu.timestamp_ns <= a
    )
    bias = imu.gyro[still].mean(0)
    turned = np.sum((imu.gyro[sel] - bias) * 5e-3, axis=0)  # rad about the IMU (LiDAR) axes
    R_a = T[np.argmin(np.abs(t - a)), :3, :3]
    R_b = T[np.argmin(np.abs(t - b)), :3, :3]
    truth = Rotation.from_matrix(R_a.T @ R_b).as_rotvec()
    assert np.abs(turned - truth).max() < 0.003
