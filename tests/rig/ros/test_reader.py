"""BagReader through open_recording, on bags written by rosbags' and mcap's own writers: ROS 1,
ROS 2 sqlite3 and MCAP folders, bare MCAP; CustomMsg of both Livox drivers and PointCloud2; the
IMU; the summary; the errors for absent, mistyped and unknown topics."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from rig.errors import FormatError
from rig.livox import ImuSamples, LidarPoints
from rig.recording import open_recording, summarize
from tests.rig.ros.conftest import T0, imu_series, rosbags_bag, scan, store

KINDS = ["rosbag1", "sqlite3", "mcap", "bare-mcap"]


def _name(kind: str) -> str:
    return {"rosbag1": "drive.bag", "bare-mcap": "drive.mcap"}.get(kind, "drive")


def _read(path, **kw) -> tuple[LidarPoints, ImuSamples]:
    with open_recording(path, **kw) as rec:
        batches = list(rec.chunks())
    return (LidarPoints.concat([b.points for b in batches]),
            ImuSamples.concat([b.imu for b in batches]))  # fmt: skip


def _scans(k: int = 3, n: int = 300):
    return [scan(n, T0 + i * 100_000_000, seed=i) for i in range(k)]


@pytest.mark.parametrize("kind", KINDS)
def test_custom_msg_points_times_tags_and_imu(tmp_path, kind):
    scans, imu = _scans(), imu_series(60)
    path = rosbags_bag(tmp_path / _name(kind), kind, scans, imu_samples=imu)
    pts, got_imu = _read(path)
    assert np.array_equal(pts.xyz, np.concatenate([s.xyz for s in scans]))
    assert np.array_equal(pts.timestamp_ns, np.concatenate([s.t_ns for s in scans]))
    assert np.array_equal(pts.tag, np.concatenate([s.tag for s in scans]))
    assert np.array_equal(pts.reflectivity, np.concatenate([s.reflectivity for s in scans]))
    assert pts.valid.sum() == len(pts) - 2 * len(scans)  # the (0, 0, 0) slots
    assert np.array_equal(got_imu.timestamp_ns, [t for t, _, _ in imu])
    assert np.allclose(got_imu.gyro, [g for _, g, _ in imu], atol=1e-6)
    assert np.allclose(got_imu.acc, [a for _, _, a in imu], atol=1e-6)


def test_livox_ros_driver2_custom_msg_in_ros1(tmp_path):
    scans = _scans(2)
    path = rosbags_bag(tmp_path / "d2.bag", "rosbag1", scans, package="livox_ros_driver2")
    pts, _ = _read(path)
    assert np.array_equal(pts.timestamp_ns, np.concatenate([s.t_ns for s in scans]))


@pytest.mark.parametrize("kind", ["rosbag1", "mcap"])
def test_pointcloud2_with_and_without_point_times(tmp_path, kind):
    scans = _scans(2)
    timed = rosbags_bag(tmp_path / f"t{_name(kind)}", kind, scans, as_pointcloud2=True)
    pts, _ = _read(timed)
    assert np.array_equal(pts.xyz, np.concatenate([s.xyz for s in scans]))
    assert np.array_equal(pts.reflectivity, np.concatenate([s.reflectivity for s in scans]))
    # livox_ros_driver2's f64 absolute ns: 256 ns steps at today's epoch
    t = np.concatenate([s.t_ns for s in scans])
    assert np.abs(pts.timestamp_ns - t).max() <= 128
    with open_recording(timed) as rec:
        assert summarize(rec)["point_times"] == "timestamp"
    untimed = rosbags_bag(tmp_path / f"u{_name(kind)}", kind, scans, as_pointcloud2=True,
                          time_field=None)  # fmt: skip
    pts, _ = _read(untimed)
    assert np.array_equal(np.unique(pts.timestamp_ns), [int(s.t_ns[0]) for s in scans])
    with open_recording(untimed) as rec:
        assert summarize(rec)["point_times"] == "header stamp"


def test_summary_has_the_pcap_keys_and_the_topics(tmp_path):
    scans = _scans()
    path = rosbags_bag(tmp_path / "drive.bag", "rosbag1", scans, imu_samples=imu_series(60))
    with open_recording(path) as rec:
        s = summarize(rec)
    xyz = np.concatenate([s.xyz for s in scans])
    real = xyz[(xyz != 0).any(axis=1)]
    assert s["format"] == "rosbag1" and s["points"] == len(real)
    assert s["zero_points"] == 2 * len(scans)
    assert np.allclose(s["mean_xyz"], real.astype(np.float64).mean(axis=0))
    assert s["first_stamp_ns"] == int(scans[0].t_ns[0])
    assert s["imu_packets"] == 60 and s["point_packets"] == 3
    assert s["lidar_topic"]["type"] == "livox_ros_driver/msg/CustomMsg"
    topics = {t["topic"]: t for t in s["topics"]}
    assert topics["/livox/imu"]["count"] == 60
    assert topics["/livox/imu"]["rate_hz"] == pytest.approx(200.0)
    assert topics["/livox/lidar"]["span_s"] == pytest.approx(
        (int(scans[-1].t_ns[-1]) - int(scans[0].t_ns[-1])) / 1e9
    )


def test_reader_sees_a_bag_by_content_not_suffix(tmp_path):
    path = rosbags_bag(tmp_path / "drive.bag", "rosbag1", _scans(1))
    disguised = tmp_path / "drive.pcap"
    path.rename(disguised)
    with open_recording(disguised) as rec:
        assert rec.format == "rosbag1"
    folder = rosbags_bag(tmp_path / "ros2", "sqlite3", _scans(1))
    with open_recording(folder / "metadata.yaml") as rec:
        assert rec.format == "rosbag2"
    db3 = next(folder.glob("*.db3"))
    with open_recording(db3) as rec:
        assert len(_read(db3)[0]) == 300 and rec.format == "rosbag2"


def test_ros2_bag_without_definitions_uses_the_known_ones(tmp_path):
    """Before Iron a ROS 2 bag names its types only: the Livox and standard ones are known."""
    folder = rosbags_bag(tmp_path / "humble", "sqlite3", _scans(2), imu_samples=imu_series(20))
    db3 = next(folder.glob("*.db3"))
    with sqlite3.connect(db3) as db:
        db.execute("DELETE FROM message_definitions")
    pts, imu = _read(folder)
    assert len(pts) == 600 and len(imu) == 20


def test_unknown_type_without_definition_is_refused_by_name(tmp_path):
    ts = store(False)
    from rosbags.typesys import get_types_from_msg

    ts.register(get_types_from_msg("uint32 offset_time\nfloat32 x\n", "acme/msg/Odd"))
    folder = tmp_path / "odd"
    from rosbags.rosbag2 import Writer

    with Writer(folder, version=9) as w:
        c = w.add_connection("/livox/lidar", "acme/msg/Odd", typestore=ts)
        w.write(c, T0, ts.serialize_cdr(ts.types["acme/msg/Odd"](1, 2.0), "acme/msg/Odd"))
    with pytest.raises(FormatError, match="acme/msg/Odd, expected"):
        open_recording(folder)


def test_absent_and_mistyped_topics(tmp_path):
    path = rosbags_bag(tmp_path / "drive.bag", "rosbag1", _scans(1), imu_samples=imu_series(3))
    with pytest.raises(
        FormatError, match=r"no topic /lidar \(its point cloud topics: /livox/lidar\)"
    ):
        open_recording(path, topic="/lidar")
    with pytest.raises(FormatError, match="is sensor_msgs/msg/Imu, expected"):
        open_recording(path, topic="/livox/imu")
    with pytest.raises(FormatError, match="no topic /imu"):
        open_recording(path, imu_topic="/imu", imu_required=True)
    with open_recording(path, imu_topic="/imu") as rec:  # the default topic may be absent
        assert len(_read(path, imu_topic="/imu")[1]) == 0 and rec.format == "rosbag1"


def test_point_num_that_disagrees(tmp_path):
    path = rosbags_bag(tmp_path / "bad.bag", "rosbag1", _scans(3), point_num_delta=1)
    with pytest.raises(FormatError, match="point_num 301, holds 300"):
        _read(path)
    with open_recording(path, strict=False) as rec:
        s = summarize(rec)
    assert s["bad_packets"] == {"count": 3, "by_reason": {"point_num": 3}}
    assert s["points"] == 0


def test_frames_are_the_point_messages(tmp_path):
    path = rosbags_bag(tmp_path / "drive.bag", "rosbag1", _scans(3), imu_samples=imu_series(60))
    with open_recording(path) as rec:
        frames = [f for f in rec.frames() if len(f.batch.points)]
        sweeps = list(rec.sweeps(50_000_000))
    assert [len(f.batch.points) for f in frames] == [300, 300, 300]
    # IMU samples come out in time order with the points: none is late for a 50 ms sweep
    assert rec.stats.late_imu == 0 and rec.stats.late_points == 0
    assert sum(len(s.imu) for s in sweeps) == 60


def test_mcap_of_ros1_messages(tmp_path):
    """`mcap convert` of a ROS 1 bag: ros1msg schemas and ROS 1 serialisation in an MCAP file."""
    from mcap.writer import Writer

    from tests.rig.ros.conftest import custom_msg

    ts = store(True)
    msgtype = "livox_ros_driver/msg/CustomMsg"
    scans = _scans(2)
    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros1")
        text = ts.generate_msgdef(msgtype)[0]
        schema = w.register_schema("livox_ros_driver/CustomMsg", "ros1msg", text.encode())
        channel = w.register_channel("/livox/lidar", "ros1", schema)
        for s in scans:
            data = ts.serialize_ros1(custom_msg(ts, True, s, "livox_ros_driver"), msgtype)
            w.add_message(channel, log_time=int(s.t_ns[-1]), data=bytes(data), publish_time=0)
        w.finish()
    pts, _ = _read(path)
    assert np.array_equal(pts.timestamp_ns, np.concatenate([s.t_ns for s in scans]))
    assert np.array_equal(pts.xyz, np.concatenate([s.xyz for s in scans]))
