"""`SceneWriter`: an MCAP file of Foxglove's own schemas (point clouds, images, camera
calibrations, transforms), to look at in 3D in Foxglove.

The messages are Foxglove's protobuf schemas (the `foxglove-schemas-protobuf` package): binary,
so millions of points cost 16 bytes each rather than a base64 string in JSON, and each schema is
stored once in the file as a FileDescriptorSet, which Foxglove and any protobuf reader decode
without our code. The file is zstd-compressed and written atomically (`rig.files.OutputFile`).

Transforms follow `rig.geometry`: `transform(parent, child, T_parent_child)` with T mapping
child points into the parent frame, which is what a foxglove.FrameTransform states.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from rig.files import OutputFile

TF_TOPIC = "/tf"


def _descriptor_set(message_class: Any) -> bytes:
    """The FileDescriptorSet of a protobuf message class and every file it depends on."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    out = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: Any) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(out.file.add())

    add(message_class.DESCRIPTOR.file)
    return out.SerializeToString()


def _time(t_ns: int) -> Any:
    from google.protobuf.timestamp_pb2 import Timestamp

    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return Timestamp(seconds=sec, nanos=nsec)


class SceneWriter:
    """Writes foxglove.* messages into an MCAP file (see the module docstring). Use as a
    context manager; `counts` gives the messages written per topic."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self._out: OutputFile | None = None
        self._writer: Any = None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def __enter__(self) -> SceneWriter:
        from mcap.writer import CompressionType, Writer

        self._out = OutputFile(self.path).__enter__()
        self._writer = Writer(self._out.file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="lead-toolkit")
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *_: object) -> None:
        assert self._out is not None
        if exc_type is None:
            self._writer.finish()
        self._out.__exit__(exc_type)

    def _write(self, topic: str, t_ns: int, message: Any) -> None:
        name = message.DESCRIPTOR.full_name
        if name not in self._schemas:
            self._schemas[name] = self._writer.register_schema(
                name, "protobuf", _descriptor_set(type(message))
            )
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(
                topic, "protobuf", self._schemas[name]
            )
        t = int(t_ns)
        self._writer.add_message(self._channels[topic], log_time=t, publish_time=t,
                                 data=message.SerializeToString())  # fmt: skip
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def point_cloud(
        self, topic: str, t_ns: int, frame_id: str, xyz: np.ndarray,
        fields: dict[str, np.ndarray] | None = None,
    ) -> None:  # fmt: skip
        """A foxglove.PointCloud: xyz (N, 3) metres in `frame_id`, plus (N,) float32 fields
        (intensity, depth, ...) Foxglove can colour by."""
        from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
        from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

        extra = dict(fields or {})
        names = ["x", "y", "z", *extra]
        rec = np.empty(len(xyz), [(n, "<f4") for n in names])
        for i, c in enumerate("xyz"):
            rec[c] = xyz[:, i]
        for name, values in extra.items():
            rec[name] = values
        msg = PointCloud(
            timestamp=_time(t_ns),
            frame_id=frame_id,
            point_stride=rec.dtype.itemsize,
            fields=[
                PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
                for i, n in enumerate(names)
            ],
            data=rec.tobytes(),
        )
        msg.pose.orientation.w = 1.0
        self._write(topic, t_ns, msg)

    def image(self, topic: str, t_ns: int, frame_id: str, image: np.ndarray) -> None:
        """A foxglove.RawImage of an (H, W, 3) RGB or (H, W) grey, uint8 image."""
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

        img = np.ascontiguousarray(image, np.uint8)
        h, w = img.shape[:2]
        encoding = "rgb8" if img.ndim == 3 else "mono8"
        msg = RawImage(timestamp=_time(t_ns), frame_id=frame_id, width=w, height=h,
                       encoding=encoding, step=img.strides[0], data=img.tobytes())  # fmt: skip
        self._write(topic, t_ns, msg)

    def camera_calibration(self, topic: str, t_ns: int, frame_id: str, intrinsics: Any) -> None:
        """A foxglove.CameraCalibration of a `rig.camera.Intrinsics` (OpenCV plumb bob or
        rational polynomial distortion)."""
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

        K = np.asarray(intrinsics.K, np.float64)
        P = np.hstack([K, np.zeros((3, 1))])
        dist = list(intrinsics.dist)
        model = "rational_polynomial" if len(dist) == 8 else "plumb_bob"
        msg = CameraCalibration(
            timestamp=_time(t_ns), frame_id=frame_id, width=int(intrinsics.width),
            height=int(intrinsics.height), distortion_model=model,
            D=dist + [0.0] * (5 - len(dist)) if model == "plumb_bob" else dist,
            K=K.reshape(-1).tolist(), R=np.eye(3).reshape(-1).tolist(), P=P.reshape(-1).tolist(),
        )  # fmt: skip
        self._write(topic, t_ns, msg)

    def transform(self, t_ns: int, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        """A foxglove.FrameTransform on /tf: `child`'s pose in `parent` (T maps child points
        into the parent frame)."""
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

        T = np.asarray(T_parent_child, np.float64)
        x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()
        msg = FrameTransform(timestamp=_time(t_ns), parent_frame_id=parent, child_frame_id=child)
        msg.translation.x, msg.translation.y, msg.translation.z = (float(v) for v in T[:3, 3])
        msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = float(x), float(y), \
            float(z), float(w)  # fmt: skip
        self._write(TF_TOPIC, t_ns, msg)
