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
