"""SceneWriter's MCAP read back with the mcap reader and the foxglove protobuf classes, the
schemas decoded from the file's own FileDescriptorSets."""

from __future__ import annotations

import contextlib

import numpy as np
from mcap.reader import make_reader

from rig.camera import Intrinsics
from rig.foxglove import SceneWriter
from rig.geometry import make_T


def read_scene(path):
    """{topic: [(schema name, protobuf message)]}, decoded with classes built from the
    file's descriptors (not the package's), as Foxglove would."""
    from google.protobuf import descriptor_pool, message_factory
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    out: dict = {}
    pool = descriptor_pool.DescriptorPool()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "protobuf" and channel.message_encoding == "protobuf"
            try:
                desc = pool.FindMessageTypeByName(schema.name)
            except KeyError:
                for fd in FileDescriptorSet.FromString(schema.data).file:
                    with contextlib.suppress(TypeError):  # already added by another schema
                        pool.Add(fd)
                desc = pool.FindMessageTypeByName(schema.name)
            cls = message_factory.GetMessageClass(desc)
            out.setdefault(channel.topic, []).append((schema.name, cls.FromString(message.data)))
    return out


def cloud_array(msg) -> np.ndarray:
    names = [f.name for f in msg.fields]
    dt = np.dtype({"names": names, "formats": ["<f4"] * len(names),
                   "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_stride})  # fmt: skip
    return np.frombuffer(msg.data, dt)


def test_scene_roundtrip(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(100, 3)).astype(np.float32)
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    T = make_T(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]), [1.0, 2.0, 3.0])
    k = Intrinsics(640, 480, 500.0, 501.0, 320.0, 240.0, (0.1, -0.01, 0.0, 0.0, 0.001))
    with SceneWriter(tmp_path / "s.mcap") as scene:
        scene.point_cloud("/pts", 5, "lidar", xyz, {"intensity": np.arange(100, dtype=np.float32)})
        scene.image("/img", 5, "camera", img)
        scene.camera_calibration("/cal", 5, "camera", k)
        scene.transform(5, "lidar", "camera", T)
    got = read_scene(tmp_path / "s.mcap")
    ((name, cloud),) = got["/pts"]
    arr = cloud_array(cloud)
    assert name == "foxglove.PointCloud" and cloud.frame_id == "lidar"
    assert np.array_equal(np.column_stack([arr["x"], arr["y"], arr["z"]]), xyz)
    assert np.array_equal(arr["intensity"], np.arange(100))
    ((_, image),) = got["/img"]
    assert (image.width, image.height, image.encoding) == (3, 2, "rgb8")
    assert image.data == img.tobytes()
    ((_, cal),) = got["/cal"]
    assert list(cal.K) == [500, 0, 320, 0, 501, 240, 0, 0, 1] and list(cal.D)[:2] == [0.1, -0.01]
    ((_, tf),) = got["/tf"]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("lidar", "camera")
    assert [tf.translation.x, tf.translation.y, tf.translation.z] == [1.0, 2.0, 3.0]
    assert np.allclose([tf.rotation.z, tf.rotation.w], [np.sqrt(0.5), np.sqrt(0.5)])
    assert tf.timestamp.nanos == 5
