"""`BagReader`: the Livox topic of a bag (and its IMU topic) as a recording, behind the same
`rig.recording.RecordingReader` protocol as the pcap and LVX readers.

A bag holds no SDK-1 datagrams: each point message (CustomMsg or PointCloud2) is decoded into
one `PacketBatch` whose points are the message's, with the IMU samples up to the message's last
point time (the IMU topic is logged as it comes, a point message only once its frame is full, so
the IMU samples are held back and handed out in time order with the points they go with). The
batch's `packets` has one row per message (offset: the message's index in the pass; data_type 2
for a point message, 6 for an IMU one), which is what "packet" means for a bag.

strict: the first malformed message raises FormatError naming the topic and message; lenient:
it is counted in `bad` ("malformed", "point_num") and skipped, and a container that breaks
mid-file ends the pass, counted as "truncated".
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from rig.errors import FormatError
from rig.livox import PACKET_RECORD, DataType, ImuSamples, LidarPoints, PacketBatch
from rig.ros.bagfile import Topic, open_bag
from rig.ros.definitions import CUSTOM_MSG_TYPES, IMU, POINT_TYPES
from rig.ros.messages import (
    PointMessage,
    cloud_points,
    custom_points,
    imu_batch,
    imu_sample,
)

DEFAULT_LIDAR_TOPIC = "/livox/lidar"  # livox_ros_driver's
DEFAULT_IMU_TOPIC = "/livox/imu"
_IMU_HOLD = 4096  # IMU samples held back at most while no point message comes
# what a message's content can raise while it is decoded: that message's fault, never the run's
_MALFORMED = (FormatError, KeyError, TypeError, ValueError, OverflowError)


class BagReader:
    """The Livox point topic (and IMU topic) of a bag as a recording (see the module docstring).

    topic: the point topic (CustomMsg or PointCloud2), default /livox/lidar. imu_topic: the
    sensor_msgs/Imu topic, None for none; with imu_required False a missing one is no IMU,
    otherwise an error. point_times: how the latest pass timed the points (`POINT_TIMES`).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        topic: str | None = None,
        imu_topic: str | None = DEFAULT_IMU_TOPIC,
        imu_required: bool = False,
        strict: bool = True,
    ) -> None:
        self.path = Path(path)
        self.strict = strict
        with open_bag(self.path) as bag:
            self._format, self._version = bag.format, bag.version
            self.topics: dict[str, Topic] = dict(bag.topics)
            self.lidar = bag.topic(topic or DEFAULT_LIDAR_TOPIC, POINT_TYPES, "point cloud")
            self.imu: Topic | None = None
            if imu_topic is not None and (imu_required or imu_topic in bag.topics):
                self.imu = bag.topic(imu_topic, (IMU,), "IMU")
            # Decode nothing yet, but refuse a type without a usable definition now.
            bag.codec(self.lidar.name)
            if self.imu is not None:
                bag.codec(self.imu.name)
        self.point_times: str | None = None
        self._bad: dict[str, int] = {}

    @property
    def format(self) -> str:
        return self._format

    @property
    def version(self) -> str:
        return self._version

    @property
    def bad(self) -> dict[str, int]:
        return dict(self._bad)

    @property
    def skipped(self) -> dict[str, int]:
        return {}

    def chunks(self) -> Iterator[PacketBatch]:
        """One batch per point message, in log-time order, with the IMU samples up to its last
        point time (the rest at the end)."""
        self._bad = {}
        self.point_times = None
        with open_bag(self.path) as bag:
            lidar = bag.codec(self.lidar.name)
            imu = bag.codec(self.imu.name) if self.imu is not None else None
            points = custom_points if self.lidar.msgtype in CUSTOM_MSG_TYPES else cloud_points
            topics = [self.lidar.name] + ([self.imu.name] if self.imu is not None else [])
            held: list[tuple[int, list[float], list[float]]] = []
            index = 0
            messages = bag.messages(topics)
            while True:
                try:
                    item = next(messages, None)
                except FormatError:
                    if self.strict:
                        raise
                    self._count("truncated")
                    break
                if item is None:
                    break
                topic, log_ns, raw = item
                index += 1
                if imu is not None and topic == self.imu.name:  # type: ignore[union-attr]
                    try:
                        held.append(imu_sample(imu.decode(raw)))
                    except _MALFORMED as err:
                        self._bad_message(err, topic, index, log_ns, "malformed")
                    if len(held) >= _IMU_HOLD:
                        yield _batch(None, imu_batch(held), index)
                        held = []
                    continue
                try:
                    msg = points(lidar.decode(raw))
                except _MALFORMED as err:
                    reason = "point_num" if "point_num" in str(err) else "malformed"
                    self._bad_message(err, topic, index, log_ns, reason)
                    continue
                self.point_times = self.point_times or msg.point_times
                t = msg.points.timestamp_ns
                last = int(t.max()) if len(t) else msg.stamp_ns
                now = [s for s in held if s[0] <= last]
                held = [s for s in held if s[0] > last]
                yield _batch(msg, imu_batch(now), index)
            if held:
                yield _batch(None, imu_batch(held), index)

    def topic_table(self) -> list[dict]:
        """Every topic of the bag: type, message count, rate and log-time span (a ROS 1 bag's
        index gives the spans; other bags take a pass over their messages)."""
        first: dict[str, int] = {}
        last: dict[str, int] = {}
        with open_bag(self.path) as bag:
            spans = bag.log_spans()
            if spans is not None:
                first = {t: s[0] for t, s in spans.items()}
                last = {t: s[1] for t, s in spans.items()}
            else:
                try:
                    for topic, log_ns, _ in bag.messages(list(self.topics)):
                        first.setdefault(topic, log_ns)
                        last[topic] = log_ns
                except FormatError:
                    if self.strict:
                        raise  # lenient: the times up to where the container breaks
        out = []
        for name, t in sorted(self.topics.items()):
            t0, t1 = first.get(name), last.get(name)
            span = (t1 - t0) / 1e9 if t0 is not None and t1 is not None else None
            rate = (t.count - 1) / span if span and t.count > 1 else None
            out.append({"topic": name, "type": t.msgtype, "count": t.count, "rate_hz": rate,
                        "first_ns": t0, "last_ns": t1, "span_s": span})  # fmt: skip
        return out

    def _count(self, reason: str) -> None:
        self._bad[reason] = self._bad.get(reason, 0) + 1

    def _bad_message(
        self, err: Exception, topic: str, index: int, log_ns: int, reason: str
    ) -> None:
        if self.strict:
            raise FormatError(
                f"{self.path.name}: {topic} message {index} (log time {log_ns}): {err}"
            ) from None
        self._count(reason)


def _batch(msg: PointMessage | None, imu: ImuSamples, index: int) -> PacketBatch:
    """A PacketBatch of one point message (or none) and IMU samples; one packet row each."""
    n_imu = len(imu)
    rows = np.zeros(n_imu + (msg is not None), PACKET_RECORD)
    rows["offset"] = index
    rows["data_type"][:n_imu] = DataType.IMU
    rows["timestamp_ns"][:n_imu] = imu.timestamp_ns
    points = LidarPoints.empty()
    if msg is not None:
        points = msg.points
        t = points.timestamp_ns
        rows[-1]["data_type"] = DataType.EXTEND_CARTESIAN
        rows[-1]["id"] = msg.lidar_id & 0xFF
        rows[-1]["timestamp_ns"] = int(t[0]) if len(t) else msg.stamp_ns
    return PacketBatch(points, imu, rows)
