"""Bad bags: truncated files, indexes that point elsewhere, absent and mistyped topics, a
CustomMsg whose point_num lies, an image whose size disagrees with its encoding. Each is a
one-line error and exit 2 from the commands (or counted with --lenient), never a traceback or
a partial output; and the readers fuzzed like the pcap and LVX ones."""

from __future__ import annotations

import contextlib
import struct

import numpy as np
import pytest
from hypothesis import given

import cli
from rig.errors import CameraError, FormatError, LeadError
from rig.recording import open_recording, summarize
from rig.ros.frames import BagFrames
from tests.rig.recording.test_fuzz import bounded, fuzz, mutated, written
from tests.rig.ros.conftest import T0, _header, imu_series, rosbags_bag, scan, store


def _bag(tmp_path, kind="rosbag1", name="drive.bag", **kw):
    scans = [scan(200, T0 + i * 100_000_000, seed=i) for i in range(4)]
    return rosbags_bag(tmp_path / name, kind, scans, imu_samples=imu_series(20), **kw)


def _one_line_error(capsys, argv, *match: str) -> None:
    """lead-inspect ARGV exits 2 with one line holding one of `match`."""
    assert cli.inspect_main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("lead-inspect: error: "), err
    assert any(m in err for m in match), err


def test_truncated_bags(tmp_path, capsys):
    for kind, name in (("rosbag1", "t.bag"), ("bare-mcap", "t.mcap")):
        path = _bag(tmp_path, kind, name)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) * 2 // 3])
        _one_line_error(capsys, [str(path)], "(truncated or corrupt)")
        _one_line_error(capsys, [str(path), "--lenient"], "(truncated or corrupt)")


def test_indexes_that_lie(tmp_path, capsys):
    # ROS 1: the index position in the bag header points past the end of the file
    path = _bag(tmp_path)
    data = bytearray(path.read_bytes())
    at = data.index(b"index_pos=") + len(b"index_pos=")
    data[at : at + 8] = struct.pack("<Q", len(data) + 4096)
    path.write_bytes(bytes(data))
    _one_line_error(capsys, [str(path)], "unreadable bag")
    # ROS 1: the chunk info says the chunk starts 7 bytes later than it does
    path = _bag(tmp_path, name="moved.bag")
    data = bytearray(path.read_bytes())
    at = data.rindex(b"chunk_pos=") + len(b"chunk_pos=")
    (chunk_pos,) = struct.unpack_from("<Q", data, at)
    struct.pack_into("<Q", data, at, chunk_pos + 7)
    path.write_bytes(bytes(data))
    _one_line_error(capsys, [str(path)], "unreadable bag")
    # MCAP: the summary's chunk index points into the middle of a chunk
    path = _bag(tmp_path, "bare-mcap", "lie.mcap")
    data = bytearray(path.read_bytes())
    at = data.rindex(bytes([0x08]), 0, len(data) - 40)  # a chunk index record (opcode 8)
    start = at + 1 + 8 + 8 + 8  # opcode, record length, message start and end time
    (chunk_start,) = struct.unpack_from("<Q", data, start)
    struct.pack_into("<Q", data, start, chunk_start + 7)
    path.write_bytes(bytes(data))
    assert cli.inspect_main([str(path)]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_absent_and_mistyped_topics_on_the_command_line(tmp_path, capsys):
    path = _bag(tmp_path)
    _one_line_error(capsys, [str(path), "--topic", "/points"], "no topic /points")
    _one_line_error(capsys, [str(path), "--topic", "/livox/imu"], "expected")
    _one_line_error(capsys, [str(path), "--imu-topic", "/imu"], "no topic /imu")
    out = tmp_path / "out.mcap"
    assert cli.convert_main([str(path), str(out), "--topic", "/nope"]) == 2
    assert not out.exists() and capsys.readouterr().err.count("\n") == 1


def test_point_num_lie_on_the_command_line(tmp_path, capsys):
    path = _bag(tmp_path, point_num_delta=-3)
    _one_line_error(capsys, [str(path)], "point_num 197, holds 200 points")
    assert cli.inspect_main([str(path), "--lenient", "--json"]) == 0
    assert '"point_num": 4' in capsys.readouterr().out
    out = tmp_path / "o.bag"
    assert cli.convert_main([str(path), str(out)]) == 2
    assert not out.exists() and not list(tmp_path.glob(".o.bag*"))


def test_image_whose_size_disagrees_with_its_encoding(tmp_path):
    ts = store(True)
    Image = ts.types["sensor_msgs/msg/Image"]
    good = Image(_header(ts, True, T0), 4, 5, "rgb8", 0, 15, np.zeros(60, np.uint8))
    short = Image(_header(ts, True, T0 + 1), 4, 5, "rgb8", 0, 15, np.zeros(59, np.uint8))
    odd = Image(_header(ts, True, T0 + 2), 4, 5, "yuv422", 0, 10, np.zeros(40, np.uint8))
    extra = [("/cam", "sensor_msgs/msg/Image", T0 + k, m) for k, m in enumerate((good, short, odd))]
    path = _bag(tmp_path, extra=extra)
    frames = BagFrames(path, "/cam")
    assert frames.load(0).shape == (4, 5, 3)
    with pytest.raises(
        CameraError, match=r"a 5x4 rgb8 image needs .* 60 bytes, the message holds 59"
    ):
        frames.load(1)
    with pytest.raises(CameraError, match="unsupported encoding 'yuv422'"):
        frames.load(2)
    with pytest.raises(FormatError, match="no topic /camera"):
        BagFrames(path, "/camera")


# --- fuzzing -------------------------------------------------------------------------------------


def _seed(kind: str, name: str, tmp_path_factory) -> bytes:
    folder = tmp_path_factory.mktemp("bag-seed")
    scans = [scan(40, T0 + i * 100_000_000, seed=i) for i in range(3)]
    path = rosbags_bag(folder / name, kind, scans, imu_samples=imu_series(8))
    return path.read_bytes()


def _read_bag(path) -> None:
    """Strict: a result or a LeadError. Lenient: once open, reading never raises."""
    with bounded():
        with contextlib.suppress(LeadError), open_recording(path) as rec:
            summarize(rec)
        try:
            rec = open_recording(path, strict=False)
        except LeadError:
            return
        summarize(rec)


@pytest.fixture(scope="module")
def ros1_seed(tmp_path_factory):
    return _seed("rosbag1", "seed.bag", tmp_path_factory)


@pytest.fixture(scope="module")
def mcap_seed(tmp_path_factory):
    return _seed("bare-mcap", "seed.mcap", tmp_path_factory)


@fuzz(200)
@given(data=__import__("hypothesis").strategies.data())
def test_fuzz_ros1_bag(tmp_path_factory, ros1_seed, data):
    _read_bag(written(tmp_path_factory, "fuzz.bag", data.draw(mutated(ros1_seed))))


@fuzz(200)
@given(data=__import__("hypothesis").strategies.data())
def test_fuzz_mcap(tmp_path_factory, mcap_seed, data):
    _read_bag(written(tmp_path_factory, "fuzz.mcap", data.draw(mutated(mcap_seed))))


def test_a_field_length_inside_an_mcap_record_allocates_nothing(tmp_path_factory, mcap_seed):
    """The header record's opcode turned into a schema's (a fuzz case): its profile string's
    bytes become a 1.87 GB name length, which the reader must not allocate before failing."""
    data = bytearray(mcap_seed)
    assert data[8] == 0x01  # the header record, right after the magic
    data[8] = 0x03
    path = written(tmp_path_factory, "schema-header.mcap", bytes(data))
    _read_bag(path)
    with pytest.raises(FormatError, match="unreadable bag"), open_recording(path) as rec:
        summarize(rec)


_HEADER = {"stamp": {"sec": 1, "nanosec": 0}, "frame_id": "livox_frame"}


def _cloud(fields, step, records=None, n=4):
    data = np.zeros(step * n, np.uint8) if records is None else np.frombuffer(records, np.uint8)
    return {"header": _HEADER, "height": 1, "width": n, "fields": fields, "is_bigendian": False,
            "point_step": step, "row_step": step * n, "data": data, "is_dense": True}  # fmt: skip


def _field(name, offset, datatype=7, count=1):
    return {"name": name, "offset": offset, "datatype": datatype, "count": count}


@pytest.mark.parametrize(
    ("fields", "step", "match"),
    [([_field("x", 0, 7, 2), _field("y", 8), _field("z", 12)], 16, "'x' has count > 1"),
     ([_field("x", 0), _field("y", 4), _field("z", 8), _field("intensity", 12, 7, 2)], 20,
      "'intensity' has count > 1"),
     ([_field("x", 0), _field("y", 4), _field("z", 8), _field("offset_time", 12, 6, 2)], 20,
      "'offset_time' has count > 1")],
)  # fmt: skip
def test_a_pointcloud2_field_of_several_values_is_refused(fields, step, match):
    from rig.ros.messages import cloud_points

    with pytest.raises(FormatError, match=match):
        cloud_points(_cloud(fields, step))


def test_times_beyond_any_clock_are_refused():
    from rig.ros.messages import cloud_points, custom_points

    rec = np.array([(1, 1, 1, 0, 1e30)] * 4, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                              ("pad", "<f4"), ("t", "<f8")])  # fmt: skip
    fields = [_field("x", 0), _field("y", 4), _field("z", 8), _field("timestamp", 16, 8)]
    with pytest.raises(FormatError, match="beyond any clock"):
        cloud_points(_cloud(fields, 24, rec.tobytes()))
    point = [("offset_time", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
             ("reflectivity", "u1"), ("tag", "u1"), ("line", "u1")]  # fmt: skip
    msg = {"header": _HEADER, "timebase": 2**63 + 5, "point_num": 1, "lidar_id": 0,
           "points": np.zeros(1, point)}  # fmt: skip
    with pytest.raises(FormatError, match="timebase"):
        custom_points(msg)
    msg["points"] = [{"offset_time": 0}]  # a CustomPoint with a string field decodes so
    with pytest.raises(FormatError, match="plain CustomPoint records"):
        custom_points(msg)


def test_imu_values_beyond_any_sensor_are_a_malformed_message():
    from rig.ros.messages import imu_sample

    vec = {"x": 0.0, "y": 0.0, "z": 1.0}
    value = {"header": _HEADER, "angular_velocity": vec, "linear_acceleration": dict(vec, x=1e300)}
    with pytest.raises(FormatError, match="Imu values"):
        imu_sample(value)
    with pytest.raises(FormatError, match="Imu values"):
        imu_sample(dict(value, linear_acceleration=dict(vec, x=float("nan"))))


def test_a_huge_fixed_array_in_a_carried_definition_allocates_nothing():
    from rig.ros.codec import codec
    from rig.ros.definitions import parse_definition, type_store

    name = "my_msgs/msg/Pad"
    ts = type_store(parse_definition("uint8 a\nfloat64[30000000] pad\n", name), [name], False)
    with bounded(), pytest.raises(FormatError, match="fixed array of 30000000 elements"):
        codec(ts, name, "cdr").decode(b"\x00\x01\x00\x00\x05")


def test_a_stamp_past_2038_is_a_format_error_when_written():
    from rig.ros.codec import codec
    from rig.ros.messages import header

    ts = store(True)
    value = {"header": header(2**31 * 10**9, "f", True, 0), "data": "x"}
    with pytest.raises(FormatError, match="does not fit its field"):
        codec(ts, "std_msgs/msg/Header", "ros1").encode(value["header"])


def test_an_idl_topic_over_two_channels_stays_idl(tmp_path):
    from mcap.writer import Writer

    from rig.ros.bagfile import open_bag

    idl = b"module std_msgs {\n  module msg {\n    struct String {\n      string data;\n    };\n  };\n};\n"
    raw = b"\x00\x01\x00\x00" + (3).to_bytes(4, "little") + b"hi\x00"
    path = tmp_path / "idl.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        schema = w.register_schema("std_msgs/msg/String", "ros2idl", idl)
        for k in range(2):
            channel = w.register_channel("/chat", "cdr", schema, metadata={"k": str(k)})
            w.add_message(channel, 1 + k, raw, 1 + k)
        w.finish()
    with open_bag(path) as bag:
        assert bag.topics["/chat"].idl and bag.topics["/chat"].count == 2
        assert bag.codec("/chat").decode(raw) == {"data": "hi"}


def test_an_io_error_while_reading_a_bag_is_a_failed_run(tmp_path, monkeypatch, capsys):
    import errno

    from rig.ros import bagfile

    path = _bag(tmp_path)

    def broken(self):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(bagfile.BagFile, "_open", broken)
    assert cli.inspect_main([str(path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Input/output error" in err[0]
