"""lead-convert to bags: the real Tele-15 capture as a CustomMsg ROS 1 bag and a PointCloud2
ROS 2 MCAP bag reads back with the pcap's facts; every bag kind written then read gives the same
points, times, tags, reflectivities and IMU; bag to bag converts CustomMsg <-> PointCloud2; a
bag exports to PLY like its pcap; camera frames and NMEA lines go in and come back."""

from __future__ import annotations

import numpy as np
import pytest

import cli
from rig.errors import FormatError
from rig.frames import FrameFolder, write_frames
from rig.livox import ImuSamples, LidarPoints
from rig.recording import convert_recording, open_recording, read_ply, summarize
from rig.ros.bagfile import open_bag
from rig.ros.conversion import BagOptions
from rig.ros.frames import BagFrames
from tests.conftest import REAL_CAPTURE, requires_real_capture, tele15_stream, write
from tests.rig.recording.conftest import pcap_of

FACTS = ("point_slots", "points", "zero_points", "tags", "mean_xyz", "range_m", "extent_m",
         "fov_deg", "first_stamp_ns")  # fmt: skip


def _stream(path, **kw) -> tuple[LidarPoints, ImuSamples]:
    with open_recording(path, **kw) as rec:
        batches = list(rec.chunks())
    points = LidarPoints.concat([b.points for b in batches])
    return points, ImuSamples.concat([b.imu for b in batches])


def _same(a: LidarPoints, b: LidarPoints) -> None:
    order = np.argsort(a.timestamp_ns, kind="stable")
    for f in ("xyz", "reflectivity", "tag", "timestamp_ns", "valid", "return_index"):
        assert np.array_equal(getattr(a.select(order), f), getattr(b, f)), f


@requires_real_capture
@pytest.mark.parametrize(
    ("name", "argv", "fmt", "msgtype"),
    [("drive.bag", [], "rosbag1", "livox_ros_driver/msg/CustomMsg"),
     ("drive2", ["--as", "pointcloud2", "--storage", "mcap"], "rosbag2", "sensor_msgs/msg/PointCloud2")],
)  # fmt: skip
def test_real_capture_as_bag_has_the_pcap_facts(tmp_path, name, argv, fmt, msgtype):
    out = tmp_path / name
    assert cli.convert_main([str(REAL_CAPTURE), str(out), *argv]) == 0
    with open_recording(REAL_CAPTURE) as rec:
        want = summarize(rec)
    with open_recording(out) as rec:
        got = summarize(rec)
    assert got["format"] == fmt and got["lidar_topic"]["type"] == msgtype
    assert {k: got[k] for k in FACTS} == {k: want[k] for k in FACTS}
    assert got["imu_first"] == want["imu_first"] and got["imu_packets"] == 74
    # the last point's time: the last packet stamp plus its 95 later samples
    assert max(t["last_ns"] for t in got["topics"]) >= want["last_stamp_ns"] + 95 * 4160
    points, imu = _stream(out)
    pcap_points, pcap_imu = _stream(REAL_CAPTURE)
    _same(pcap_points, points)
    assert np.array_equal(imu.timestamp_ns, pcap_imu.timestamp_ns)
    assert np.array_equal(imu.acc, pcap_imu.acc) and np.array_equal(imu.gyro, pcap_imu.gyro)
    with open_bag(out) as bag:  # 10 Hz frames, as the driver publishes by default
        assert bag.topics["/livox/lidar"].count == 4


@pytest.mark.parametrize("name", ["o.bag", "o.mcap", "o_sqlite", "o_mcap"])
@pytest.mark.parametrize("points_as", ["custommsg", "pointcloud2"])
def test_every_bag_kind_roundtrips(tmp_path, name, points_as):
    src = write(tmp_path, "in.pcap", pcap_of(tele15_stream(600, seed=3).payloads))
    storage = "mcap" if name == "o_mcap" else "sqlite3"
    r = convert_recording(src, tmp_path / name, bag=BagOptions(points_as, 50, storage))
    assert r.points == 600 * 96 and r.messages["/livox/lidar"] == 5
    a, ai = _stream(src)
    b, bi = _stream(tmp_path / name)
    _same(a, b)
    assert np.array_equal(ai.timestamp_ns, bi.timestamp_ns) and np.array_equal(ai.gyro, bi.gyro)


def test_bag_to_bag_converts_custommsg_and_pointcloud2(tmp_path):
    src = write(tmp_path, "in.pcap", pcap_of(tele15_stream(300, seed=4).payloads))
    convert_recording(src, tmp_path / "a.bag")
    convert_recording(tmp_path / "a.bag", tmp_path / "b.mcap", bag=BagOptions("pointcloud2"))
    convert_recording(tmp_path / "b.mcap", tmp_path / "c", bag=BagOptions("custommsg"))
    with open_bag(tmp_path / "b.mcap") as bag:
        assert bag.topics["/livox/lidar"].msgtype == "sensor_msgs/msg/PointCloud2"
    with open_bag(tmp_path / "c") as bag:
        assert bag.topics["/livox/lidar"].msgtype == "livox_ros_driver2/msg/CustomMsg"
    a, _ = _stream(src)
    for out in ("b.mcap", "c"):
        _same(a, _stream(tmp_path / out)[0])
    with pytest.raises(FormatError, match="holds no Livox datagrams"):
        convert_recording(tmp_path / "c", tmp_path / "d.pcap")


def test_bag_exports_like_its_pcap(tmp_path):
    src = write(tmp_path, "in.pcap", pcap_of(tele15_stream(200, seed=5).payloads))
    convert_recording(src, tmp_path / "a.bag")
    convert_recording(src, tmp_path / "p.ply")
    assert cli.convert_main([str(tmp_path / "a.bag"), str(tmp_path / "b.ply")]) == 0
    p, b = read_ply(tmp_path / "p.ply"), read_ply(tmp_path / "b.ply")
    assert np.array_equal(np.sort(p, order="timestamp"), np.sort(b, order="timestamp"))


def test_frames_and_nmea_go_into_the_bag(tmp_path):
    from rig.nmea import format_rmc, read_speed_track
    from rig.ros.gnss import bag_speed_track

    src = write(tmp_path, "in.pcap", pcap_of(tele15_stream(100).payloads))
    rng = np.random.default_rng(0)
    rgb = [rng.integers(0, 255, (6, 8, 3), dtype=np.uint8) for _ in range(3)]
    mosaics = [rng.integers(0, 4095, (6, 8), dtype=np.uint16) for _ in range(3)]
    stamps = np.array([10, 20, 30], np.int64) * 10**9
    write_frames(tmp_path / "rgb", rgb, stamps)
    write_frames(tmp_path / "raw", mosaics, stamps, fmt="bayer-png", bayer="GB")
    lines = [format_rmc(1_713_598_036_000_000_000 + k * 10**9, 48.0, 11.0 + k * 1e-4, 5.0 + k)
             for k in range(4)]  # fmt: skip
    (tmp_path / "nmea.log").write_text("$GPGGA,torn\r\n" + "\r\n".join(lines) + "\r\n")
    for folder, bayer in (("rgb", None), ("raw", "GB")):
        out = tmp_path / f"{folder}.bag"
        argv = [str(src), str(out), "--frames", str(tmp_path / folder), "--nmea",
                str(tmp_path / "nmea.log")] + (["--bayer", bayer] if bayer else [])  # fmt: skip
        assert cli.convert_main(argv) == 0
        frames = BagFrames(out, "/camera/image")
        want = FrameFolder(tmp_path / folder, bayer=bayer)
        assert np.array_equal(frames.timestamps_ns, stamps) and len(frames) == 3
        for i in range(3):
            assert np.array_equal(frames.load(i), want.load(i))
        track, log = bag_speed_track(out, "/nmea_sentence"), read_speed_track(tmp_path / "nmea.log")
        assert np.array_equal(track.utc_ns, log.utc_ns) and np.array_equal(
            track.speed_mps, log.speed_mps
        )
