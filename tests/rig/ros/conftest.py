"""Bags written by the ecosystem's own writers (rosbags' ROS 1 and ROS 2 writers, the mcap
package), with messages built as rosbags message objects and serialised by rosbags, so the
readers are checked against files the toolkit's writer had no part in.

    scan(n, t0, seed) -> Scan                 random Livox points with times, tags, reflectivity
    rosbags_bag(path, kind, scans, imu=..., pointcloud2=..., extra=...) -> path
        kind: "rosbag1", "sqlite3" (ROS 2 folder), "mcap" (ROS 2 folder), "bare-mcap"
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.ros.definitions import known_types

T0 = 1_726_588_075_299_964_555


@dataclass(frozen=True)
class Scan:
    """One frame of points: (N, 3) float32 xyz, per-point ns, reflectivity, tag."""

    xyz: np.ndarray
    t_ns: np.ndarray
    reflectivity: np.ndarray
    tag: np.ndarray


def scan(n: int, t0: int, seed: int = 0, zero: int = 2) -> Scan:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-30, 30, (n, 3)).astype(np.float32)
    xyz[:zero] = 0.0
    t = t0 + np.sort(rng.integers(0, 99_000_000, n)).astype(np.int64)
    return Scan(xyz, t, rng.integers(0, 256, n).astype(np.uint8),
                rng.choice(np.array([0x10, 0x18, 0x20], np.uint8), n))  # fmt: skip


def store(ros1: bool):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ts.register(known_types(ros1))
    return ts


def _header(ts, ros1: bool, t: int, seq: int = 0, frame: str = "livox_frame"):
    T = ts.types["builtin_interfaces/msg/Time"]
    H = ts.types["std_msgs/msg/Header"]
    stamp = T(int(t) // 10**9, int(t) % 10**9)
    return H(seq, stamp, frame) if ros1 else H(stamp, frame)


def custom_msg(ts, ros1: bool, s: Scan, package: str, point_num: int | None = None):
    M = ts.types[f"{package}/msg/CustomMsg"]
    P = ts.types[f"{package}/msg/CustomPoint"]
    base = int(s.t_ns[0])
    pts = [
        P(int(t - base), float(x), float(y), float(z), int(r), int(g), 0)
        for (x, y, z), t, r, g in zip(s.xyz, s.t_ns, s.reflectivity, s.tag)
    ]
    n = len(pts) if point_num is None else point_num
    return M(_header(ts, ros1, base), base, n, 3, np.zeros(3, np.uint8), pts)


def pointcloud2(ts, ros1: bool, s: Scan, time_field: str | None = "timestamp"):
    """livox_ros_driver2's PointCloud2 layout: x y z intensity (f32) tag line (u8), with
    `timestamp` f64 absolute ns when time_field says so."""
    PF = ts.types["sensor_msgs/msg/PointField"]
    PC = ts.types["sensor_msgs/msg/PointCloud2"]
    names = ["x", "y", "z", "intensity", "tag", "line"]
    formats = ["<f4", "<f4", "<f4", "<f4", "u1", "u1"]
    codes = [7, 7, 7, 7, 2, 2]
    if time_field == "timestamp":
        names, formats, codes = [*names, "timestamp"], [*formats, "<f8"], [*codes, 8]
    offsets = [0, 4, 8, 12, 16, 17, 18][: len(names)]
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": 26})
    rec = np.zeros(len(s.t_ns), dt)
    for i, c in enumerate("xyz"):
        rec[c] = s.xyz[:, i]
    rec["intensity"], rec["tag"] = s.reflectivity, s.tag
    if time_field == "timestamp":
        rec["timestamp"] = s.t_ns.astype(np.float64)
    fields = [PF(n, o, c, 1) for n, o, c in zip(names, offsets, codes)]
    return PC(_header(ts, ros1, int(s.t_ns[0])), 1, len(rec), fields, False, 26, 26 * len(rec),
              rec.view(np.uint8), True)  # fmt: skip


def imu(ts, ros1: bool, t: int, gyro, acc):
    V = ts.types["geometry_msgs/msg/Vector3"]
    Q = ts.types["geometry_msgs/msg/Quaternion"]
    Imu = ts.types["sensor_msgs/msg/Imu"]
    z = np.zeros(9)
    return Imu(_header(ts, ros1, t), Q(0, 0, 0, 1), z, V(*gyro), z, V(*acc), z)


def rosbags_bag(
    path: Path,
    kind: str,
    scans: list[Scan],
    *,
    imu_samples: list[tuple[int, tuple, tuple]] = (),  # type: ignore[assignment]
    as_pointcloud2: bool = False,
    time_field: str | None = "timestamp",
    package: str | None = None,
    extra: list[tuple[str, str, int, object]] = (),  # type: ignore[assignment]
    point_num_delta: int = 0,
) -> Path:
    """A bag of point messages (logged at each frame's last point), IMU messages and `extra`
    (topic, msgtype, log ns, message object) messages, written by rosbags (or by mcap's writer
    for "bare-mcap")."""
    ros1 = kind == "rosbag1"
    ts = store(ros1)
    package = package or ("livox_ros_driver" if ros1 else "livox_ros_driver2")
    ptype = "sensor_msgs/msg/PointCloud2" if as_pointcloud2 else f"{package}/msg/CustomMsg"
    ser = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    msgs: list[tuple[int, str, str, bytes]] = []
    for s in scans:
        if as_pointcloud2:
            m = pointcloud2(ts, ros1, s, time_field)
        else:
            m = custom_msg(ts, ros1, s, package, len(s.t_ns) + point_num_delta)
        msgs.append((int(s.t_ns[-1]), "/livox/lidar", ptype, ser(m, ptype)))
    for t, g, a in imu_samples:
        msgs.append((t, "/livox/imu", "sensor_msgs/msg/Imu", ser(imu(ts, ros1, t, g, a),
                                                                 "sensor_msgs/msg/Imu")))  # fmt: skip
    for topic, msgtype, t, m in extra:
        msgs.append((t, topic, msgtype, ser(m, msgtype)))
    msgs.sort(key=lambda m: m[0])
    types = {topic: msgtype for _, topic, msgtype, _ in msgs}
    if kind == "bare-mcap":
        from mcap.writer import Writer

        with open(path, "wb") as f:
            w = Writer(f)
            w.start(profile="ros2")
            ids = {}
            for topic, msgtype in types.items():
                text = ts.generate_msgdef(msgtype, ros_version=2)[0]
                schema = w.register_schema(msgtype, "ros2msg", text.encode())
                ids[topic] = w.register_channel(topic, "cdr", schema)
            for t, topic, _, data in msgs:
                w.add_message(ids[topic], log_time=t, data=data, publish_time=t)
            w.finish()
        return path
    if ros1:
        from rosbags.rosbag1 import Writer as W1

        writer = W1(path)
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as W2

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = W2(path, version=9, storage_plugin=plugin)
    with writer:
        conns = {t: writer.add_connection(t, m, typestore=ts) for t, m in types.items()}
        for t, topic, _, data in msgs:
            writer.write(conns[topic], t, data)
    return path


def imu_series(n: int, t0: int = T0 + 1_000_000, period: int = 5_000_000, seed: int = 0):
    rng = np.random.default_rng(seed + 7)
    return [
        (t0 + k * period, tuple(rng.normal(0, 0.01, 3).tolist()),
         (-0.07, -0.01, 0.99 + float(rng.normal(0, 0.001))))
        for k in range(n)
    ]  # fmt: skip
