"""rig.yaml's bag keys (rig.capture): a capture whose sources are bags, and the errors for a topic
given to a file that is not a bag or a bag given without its topic."""

from __future__ import annotations

import numpy as np
import pytest

from rig.capture import CaptureError, load_rig, open_capture, save_rig
from rig.sim import simulate
from tests.rig.ros.conftest import T0, imu_series, rosbags_bag, scan


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("capbag") / "cap"
    simulate(out, "tiny", 2)
    return out


def _with(root, **sections):
    rig = load_rig(root)
    update = {k: getattr(rig, k).model_copy(update=v) for k, v in sections.items()}
    (root / "rig.yaml").unlink()
    save_rig(rig.model_copy(update=update), root)


def test_topics_only_for_bags(tiny, tmp_path):
    import shutil

    root = tmp_path / "cap"
    shutil.copytree(tiny, root)
    _with(root, lidar={"topic": "/livox/lidar"})
    with pytest.raises(CaptureError, match=r"lidar\.topic applies to a bag"):
        open_capture(root).open_lidar()
    _with(root, lidar={"topic": None}, camera={"topic": "/cam"})
    with pytest.raises(CaptureError, match=r"camera\.topic applies to a bag"):
        open_capture(root).frames()
    assert "topic" not in (root / "rig.yaml").read_text().split("camera:")[0]


def test_a_ros2_folder_as_the_lidar_recording(tiny, tmp_path):
    import shutil

    root = tmp_path / "cap"
    shutil.copytree(tiny, root)
    scans = [scan(100, T0 + k * 100_000_000, seed=k) for k in range(2)]
    rosbags_bag(root / "drive", "mcap", scans, imu_samples=imu_series(10))
    _with(root, lidar={"recording": "drive", "alternates": [], "imu_topic": "/livox/imu"})
    cap = open_capture(root)
    with cap.open_lidar() as rec:
        pts = [b.points for b in rec.chunks()]
    assert rec.format == "rosbag2" and sum(len(p) for p in pts) == 200
    assert np.array_equal(pts[0].xyz, scans[0].xyz)
    _with(root, camera={"frames": "drive"})
    with pytest.raises(CaptureError, match=r"camera\.frames drive is a bag: give camera\.topic"):
        open_capture(root).frames()
    _with(root, camera={"topic": "/livox/lidar"})
    with pytest.raises(Exception, match="is livox_ros_driver2/msg/CustomMsg, expected"):
        open_capture(root).frames()
