"""GNSS speed from a bag: sensor_msgs/NavSatFix positions (rosbags-written) give the speed the
vehicle drove; nmea_msgs/Sentence is read like the NMEA log (tests/rig/ros/test_conversion)."""

from __future__ import annotations

import numpy as np

from rig.ros.gnss import EARTH_RADIUS_M, bag_speed_track, fix_speed_track
from tests.rig.ros.conftest import T0, _header, rosbags_bag, scan, store


def test_fix_speed_track_of_a_straight_drive():
    t = T0 + np.arange(60, dtype=np.int64) * 100_000_000  # 10 Hz
    speed = 12.0  # m/s north
    lat = 48.0 + np.degrees(speed * (t - t[0]) * 1e-9 / EARTH_RADIUS_M)
    track = fix_speed_track(t, lat, np.full(60, 11.0))
    assert np.allclose(track.speed_mps, speed, rtol=1e-6) and np.array_equal(track.utc_ns, t)


def test_navsatfix_topic(tmp_path):
    ts = store(False)
    Fix, Status = ts.types["sensor_msgs/msg/NavSatFix"], ts.types["sensor_msgs/msg/NavSatStatus"]
    extra = []
    for k in range(20):
        t = T0 + k * 1_000_000_000
        east = np.degrees(5.0 * k / (EARTH_RADIUS_M * np.cos(np.radians(48.0))))
        status = -1 if k == 7 else 0  # no fix: skipped
        fix = Fix(_header(ts, False, t, frame="gps"), Status(status, 1), 48.0, 11.0 + east, 500.0,
                  np.zeros(9), 0)  # fmt: skip
        extra.append(("/fix", "sensor_msgs/msg/NavSatFix", t, fix))
    path = rosbags_bag(tmp_path / "gnss", "sqlite3", [scan(10, T0)], extra=extra)
    track = bag_speed_track(path, "/fix")
    assert track.skipped == 1 and len(track.utc_ns) == 19
    assert np.allclose(track.speed_mps, 5.0, rtol=1e-4)
