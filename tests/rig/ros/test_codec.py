"""The ROS 1 / CDR codec against rosbags' own serialisation: every message type the toolkit uses,
both encodings, bit for bit both ways; the CustomPoint layouts (19 bytes packed, 20 in CDR); and
malformed input."""

from __future__ import annotations

import numpy as np
import pytest

from rig.errors import FormatError
from rig.ros.codec import codec
from tests.rig.ros.conftest import T0, custom_msg, imu, pointcloud2, scan, store


def _messages(ts, ros1):
    from tests.rig.ros.conftest import _header

    s = scan(7, T0)
    nav = ts.types["sensor_msgs/msg/NavSatFix"](
        _header(ts, ros1, T0), ts.types["sensor_msgs/msg/NavSatStatus"](0, 1),
        48.1, 11.5, 520.0, np.arange(9.0), 2,
    )  # fmt: skip
    img = ts.types["sensor_msgs/msg/Image"](
        _header(ts, ros1, T0), 2, 3, "rgb8", 0, 9, np.arange(18, dtype=np.uint8)
    )
    sentence = ts.types["nmea_msgs/msg/Sentence"](_header(ts, ros1, T0), "$GPRMC,x*00")
    return {
        "livox_ros_driver/msg/CustomMsg": custom_msg(ts, ros1, s, "livox_ros_driver"),
        "livox_ros_driver2/msg/CustomMsg": custom_msg(ts, ros1, s, "livox_ros_driver2"),
        "sensor_msgs/msg/PointCloud2": pointcloud2(ts, ros1, s),
        "sensor_msgs/msg/Imu": imu(ts, ros1, T0, (0.1, 0.2, 0.3), (0.0, 0.0, 1.0)),
        "sensor_msgs/msg/NavSatFix": nav,
        "sensor_msgs/msg/Image": img,
        "nmea_msgs/msg/Sentence": sentence,
    }


@pytest.mark.parametrize("ros1", [True, False], ids=["ros1", "cdr"])
def test_decode_encode_match_rosbags_bit_for_bit(ros1):
    ts = store(ros1)
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    for msgtype, msg in _messages(ts, ros1).items():
        raw = bytes(ser(msg, msgtype))
        c = codec(ts, msgtype, "ros1" if ros1 else "cdr")
        value = c.decode(raw)
        assert c.encode(value) == raw, msgtype
    value = codec(ts, "sensor_msgs/msg/NavSatFix", "ros1" if ros1 else "cdr").decode(
        bytes(ser(_messages(ts, ros1)["sensor_msgs/msg/NavSatFix"], "sensor_msgs/msg/NavSatFix"))
    )
    assert value["latitude"] == 48.1 and value["status"] == {"status": 0, "service": 1}
    assert np.array_equal(value["position_covariance"], np.arange(9.0))


@pytest.mark.parametrize(("ros1", "stride"), [(True, 19), (False, 20)], ids=["ros1", "cdr"])
def test_custom_points_are_one_record_array_of_the_encoding_stride(ros1, stride):
    ts = store(ros1)
    s = scan(50, T0)
    msgtype = "livox_ros_driver2/msg/CustomMsg"
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    raw = bytes(ser(custom_msg(ts, ros1, s, "livox_ros_driver2"), msgtype))
    pts = codec(ts, msgtype, "ros1" if ros1 else "cdr").decode(raw)["points"]
    assert isinstance(pts, np.ndarray) and pts.strides == (stride,)
    assert np.array_equal(pts["x"], s.xyz[:, 0]) and np.array_equal(pts["tag"], s.tag)
    assert np.array_equal(pts["offset_time"], s.t_ns - s.t_ns[0])


def test_malformed_messages_raise_format_errors():
    ts = store(False)
    msgtype = "livox_ros_driver2/msg/CustomMsg"
    c = codec(ts, msgtype, "cdr")
    raw = bytes(ts.serialize_cdr(custom_msg(ts, False, scan(5, T0), "livox_ros_driver2"), msgtype))
    with pytest.raises(FormatError, match="message ends first"):
        c.decode(raw[:-5])
    with pytest.raises(FormatError, match="expected a CDR message"):
        c.decode(b"\x01\x00\x00\x00" + raw[4:])
    with pytest.raises(FormatError, match="left over"):
        c.decode(raw + bytes(8))
    huge = bytearray(raw)
    huge[-5 * 20 + 1 - 4 : -5 * 20 + 1] = (2**31).to_bytes(4, "little")  # the points' count
    with pytest.raises(FormatError, match="2147483648 x 19-byte elements"):
        c.decode(bytes(huge))
    s = codec(ts, "nmea_msgs/msg/Sentence", "cdr")
    good = s.encode({"header": {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "g"},
                     "sentence": "ab"})  # fmt: skip
    with pytest.raises(FormatError, match="not UTF-8"):
        s.decode(good[:-3] + b"\xff\xfe\x00")
    with pytest.raises(FormatError, match="unknown message type acme/msg/None"):
        codec(ts, "acme/msg/None", "cdr")
