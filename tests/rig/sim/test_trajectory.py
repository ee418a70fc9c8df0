"""The drive: smooth, exactly still at the stations, IMU readings from the motion."""

from __future__ import annotations

import numpy as np
import pytest

from rig.geometry import make_T
from rig.sim.trajectory import GRID_NS, MAX_ACCEL, imu_readings, plan_drive

T0 = 1_700_000_000_000_000_000


@pytest.fixture(scope="module")
def drive():
    return plan_drive(
        np.random.default_rng(3), T0, lead_in_m=10.0, station_gap_m=25.0, lead_out_m=5.0,
        n_stations=2, dwell_s=2.0, cruise_mps=6.0, lane_y=-1.6,
    )  # fmt: skip


def test_stops_are_exactly_still_where_planned(drive):
    assert len(drive.stops) == 2
    assert [s.x_m for s in drive.stops] == pytest.approx([10.0, 35.0], abs=0.01)
    for s in drive.stops:
        assert s.end_ns - s.start_ns == pytest.approx(2e9, abs=GRID_NS)
        t = s.start_ns + (s.end_ns - s.start_ns) * np.arange(50, dtype=np.int64) // 49
        R, p = drive.poses(t)
        assert np.ptp(p, axis=0).max() < 1e-9
        assert np.abs(R - R[0]).max() < 1e-12
    moving = drive.speed[
        (drive.grid_ns > drive.stops[0].end_ns) & (drive.grid_ns < drive.stops[1].start_ns)
    ]
    assert moving.min() > 0 and moving.max() <= 6.0 * 1.1 + 1e-9


def test_speed_is_smooth_and_yaw_mild(drive):
    acc = np.diff(drive.speed) / (GRID_NS * 1e-9)
    assert np.abs(acc).max() <= MAX_ACCEL * 1.001
    assert np.abs(np.diff(acc)).max() < 0.01  # no jumps in acceleration
    yaw = drive.rpy[:, 2]
    assert 0.002 < np.abs(yaw).max() < np.radians(3.0)
    assert drive.xyz[:, 0].max() == pytest.approx(40.0, abs=0.05)


def test_poses_interpolate_to_rotations(drive):
    t = drive.t0_ns + np.arange(0, drive.end_ns - drive.t0_ns, 1_234_567, dtype=np.int64)
    R, _ = drive.poses(t)
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max()
    assert err < 1e-8


def test_imu_at_rest_reads_gravity_and_no_rotation(drive):
    s = drive.stops[0]
    t = s.start_ns + 50_000_000 + np.arange(20, dtype=np.int64) * 50_000_000
    gyro, acc = imu_readings(drive, np.eye(4), t)
    assert np.abs(gyro).max() < 1e-9
    assert np.allclose(acc, [0, 0, 1.0], atol=1e-6)
    # a sensor pitched 10 degrees down sees gravity leaning forward-down
    c, si = np.cos(np.radians(10)), np.sin(np.radians(10))
    T = make_T(np.array([[c, 0, si], [0, 1, 0], [-si, 0, c]]))
    _, acc_p = imu_readings(drive, T, t)
    assert np.allclose(acc_p[0], [-si, 0, c], atol=1e-6)


def test_imu_while_braking_reads_deceleration(drive):
    k = np.argmin(np.diff(drive.speed))  # hardest braking
    t = np.array([drive.t0_ns + k * GRID_NS])
    _, acc = imu_readings(drive, np.eye(4), t)
    a = (drive.speed[k + 1] - drive.speed[k]) / (GRID_NS * 1e-9)
    pitch = drive.rpy[k, 1]  # the nose dips: gravity leans into the reading too
    assert acc[0, 0] * 9.80665 == pytest.approx(
        a * np.cos(pitch) - 9.80665 * np.sin(pitch), rel=0.01
    )
    assert pitch > 0.005
