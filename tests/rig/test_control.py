"""SDK-1 control protocol: CRCs against published frames, every command's round trip, every
malformed frame, and the client against the fake Tele-15 on loopback."""

from __future__ import annotations

import socket
import struct
import time
from datetime import UTC, datetime

import numpy as np
import pytest

from rig import control as c
from rig.errors import ControlError, SyncError
from rig.fake_lidar import FakeTele15, ReplayPackets
from rig.livox import cartesian_samples, encode_packets
from rig.timebase import UtcTime

# Published frames (facts, from the Livox reference notes and OpenPyLivox's comments/constants).
SET_UTC_2020_09_10_1715 = bytes.fromhex("AA0117000000006439010A14090A1100E9A435D0337994")
HANDSHAKE_192_168_1_33 = bytes.fromhex("aa011900000000dc580001c0a8012152c351c352c363925b8b")
HEARTBEAT_SEQ0 = bytes.fromhex("aa010f0000000004d7000338ba8d0c")


def reframe(buf: bytes, *, pre: bytes | None = None, fix_crc16=True, fix_crc32=True) -> bytes:
    """A frame with its preamble replaced and the CRCs recomputed, to corrupt one thing at once."""
    b = bytearray(buf)
    if pre is not None:
        b[: len(pre)] = pre
    if fix_crc16:
        b[7:9] = struct.pack("<H", c.crc16(bytes(b[:7])))
    if fix_crc32:
        b[-4:] = struct.pack("<I", c.crc32(bytes(b[:-4])))
    return bytes(b)


# --- CRCs and frames -------------------------------------------------------------------------------


def test_set_utc_test_vector_reproduced_exactly():
    utc = UtcTime(2020, 9, 10, 17, 15, 0)
    assert utc.microsecond_of_hour == 900_000_000
    assert c.set_utc_frame(c.SetUtcRequest.of(utc), seq=0) == SET_UTC_2020_09_10_1715
    assert c.crc16(SET_UTC_2020_09_10_1715[:7]) == 0x3964
    assert c.crc32(SET_UTC_2020_09_10_1715[:-4]) == 0x947933D0


def test_handshake_and_heartbeat_frames_match_published_bytes():
    req = c.HandshakeRequest("192.168.1.33", data_port=50002, cmd_port=50001, sensor_port=50002)
    assert c.handshake_frame(req, seq=0) == HANDSHAKE_192_168_1_33
    assert c.heartbeat_frame(seq=0) == HEARTBEAT_SEQ0
    frame = c.decode_frame(HANDSHAKE_192_168_1_33)
    assert frame.command == c.HANDSHAKE and frame.cmd_type == c.CmdType.CMD
    assert c.HandshakeRequest.unpack(frame.data) == req


def test_crc16_differs_from_the_standard_seed():
    # The seed matters: MCRF4XX proper starts from 0xFFFF.
    assert c.crc16(b"123456789", seed=0xFFFF) == 0x6F91  # the catalogue check value
    assert c.crc16(b"123456789") != 0x6F91


ROUND_TRIPS = [
    (c.BroadcastInfo("3WEDH7600101621", 3), c.broadcast_frame, c.CmdType.MSG, c.BROADCAST),
    (c.HandshakeRequest("127.0.0.1", 56001, 55501, 56002), c.handshake_frame, c.CmdType.CMD, c.HANDSHAKE),
    (c.SamplingRequest(True), lambda r, s: c.sampling_frame(r.start, s), c.CmdType.CMD, c.SAMPLING),
    (c.SamplingRequest(False), lambda r, s: c.sampling_frame(r.start, s), c.CmdType.CMD, c.SAMPLING),
    (c.SetUtcRequest(2031, 12, 31, 23, 3_599_000_000), c.set_utc_frame, c.CmdType.CMD, c.SET_UTC),
    (c.HeartbeatAck(0, c.WorkState.NORMAL, 1, 0x40006840), c.heartbeat_ack_frame, c.CmdType.ACK, c.HEARTBEAT),
    (c.GenericAck(1), lambda r, s: c.generic_ack_frame(c.SET_UTC, s, r.ret_code), c.CmdType.ACK, c.SET_UTC),
]  # fmt: skip


@pytest.mark.parametrize(("record", "build", "cmd_type", "command"), ROUND_TRIPS)
def test_every_command_round_trips(record, build, cmd_type, command):
    buf = build(record, 0xBEEF)
    frame = c.decode_frame(buf)
    assert (frame.cmd_type, frame.seq, frame.command) == (cmd_type, 0xBEEF, command)
    assert len(buf) == c.MIN_FRAME_SIZE + record.SIZE
    assert type(record).unpack(frame.data) == record
    assert frame.encode() == buf


@pytest.mark.parametrize(
    "buf",
    [c.heartbeat_frame(7), c.disconnect_frame(65535)],
)
def test_commands_without_body_round_trip(buf):
    frame = c.decode_frame(buf)
    assert frame.data == b"" and len(buf) == c.MIN_FRAME_SIZE
    assert frame.encode() == buf


def test_broadcast_body_layout():
    data = c.BroadcastInfo("0TFDFCE00502151", 2).pack()
    assert data == b"0TFDFCE00502151\0" + b"\x02\x00\x00"


def test_set_utc_request_fields_round_trip_through_ns():
    req = c.SetUtcRequest(2024, 2, 29, 23, 1_234_567_890)
    assert c.SetUtcRequest.unpack(req.pack()) == req
    hour = datetime(2024, 2, 29, 23, tzinfo=UTC).timestamp()
    assert req.to_ns() == int(hour) * 10**9 + 1_234_567_890_000
    utc = UtcTime.from_ns(req.to_ns())
    assert (utc.year, utc.month, utc.day, utc.hour, utc.minute, utc.second) == (
        2024,
        2,
        29,
        23,
        20,
        34,
    )
    assert utc.to_ns() == req.to_ns() - 567_890_000


MALFORMED = [
    (SET_UTC_2020_09_10_1715[:8], "truncated control frame: 8 bytes, expected at least 15"),
    (b"\xab" + SET_UTC_2020_09_10_1715[1:], r"expected start of frame 0xAA, found 0xAB \(at byte 0\)"),
    (reframe(SET_UTC_2020_09_10_1715, pre=b"\xaa\x02"), "expected control protocol version 1, found 2"),
    (reframe(SET_UTC_2020_09_10_1715, fix_crc16=False, pre=b"\xaa\x01\x17\x00\x00\x01"),
     r"preamble CRC16 mismatch: frame says 0x3964, computed 0x[0-9A-F]{4} \(at byte 7\)"),
    (reframe(SET_UTC_2020_09_10_1715, pre=b"\xaa\x01\x0e\x00"), "length field 14 is outside 15..1400"),
    (reframe(SET_UTC_2020_09_10_1715, pre=b"\xaa\x01\x79\x05"), "length field 1401 is outside"),
    (reframe(SET_UTC_2020_09_10_1715, pre=b"\xaa\x01\x18\x00"),
     "truncated control frame: length field says 24 bytes, found 23"),
    (reframe(SET_UTC_2020_09_10_1715 + b"\0", pre=b"\xaa\x01\x17\x00", fix_crc32=False),
     "length field says 23 bytes, but the datagram has 24"),
    (reframe(SET_UTC_2020_09_10_1715, pre=b"\xaa\x01\x17\x00\x03"), "expected cmd_type 0 .* found 3"),
    (SET_UTC_2020_09_10_1715[:-1] + b"\x95",
     r"frame CRC32 mismatch: frame says 0x957933D0, computed 0x947933D0 \(at byte 19\)"),
    (SET_UTC_2020_09_10_1715[:12] + b"\x0b" + SET_UTC_2020_09_10_1715[13:], "frame CRC32 mismatch"),
]  # fmt: skip


@pytest.mark.parametrize(("buf", "message"), MALFORMED)
def test_malformed_frames_say_what_was_expected(buf, message):
    with pytest.raises(ControlError, match=message):
        c.decode_frame(buf)


BAD_BODIES = [
    (lambda: c.HandshakeRequest.unpack(b"\0" * 9), "handshake request needs 10 data bytes, found 9"),
    (lambda: c.HeartbeatAck.unpack(b"\0" * 8), "heartbeat ACK needs 7 data bytes, found 8"),
    (lambda: c.BroadcastInfo.unpack(b"\0" * 18), "broadcast message needs 19 data bytes, found 18"),
    (lambda: c.SamplingRequest.unpack(b"\x02"), "sample_ctrl must be 0 .* found 2"),
    (lambda: c.GenericAck.unpack(b""), "ACK needs at least 1 data byte"),
    (lambda: c.SetUtcRequest.unpack(bytes([20, 13, 1, 0, 0, 0, 0, 0])), "month must be 1 to 12, got 13"),
    (lambda: c.SetUtcRequest.unpack(bytes([21, 2, 29, 0, 0, 0, 0, 0])), "day must be 1 to 28"),
    (lambda: c.SetUtcRequest.unpack(bytes([20, 1, 1, 0]) + struct.pack("<I", 3_600_000_000)),
     "microsecond must be below 3600000000"),
    (lambda: c.HandshakeRequest("localhost-ish", 1, 2, 3).pack(), "expected an IPv4 address"),
    (lambda: c.HandshakeRequest("127.0.0.1", 0, 2, 3).pack(), "data_port must be 1 to 65535, got 0"),
    (lambda: c.BroadcastInfo("X" * 16).pack(), "at most 15 characters, got 16"),
    (lambda: c.Frame(c.CmdType.CMD, 70000, 0, 3).encode(), "sequence number must be 0 to 65535"),
    (lambda: c.Frame(c.CmdType.CMD, 0, 0, 3, b"\0" * 1386).encode(), "1401 bytes exceeds the 1400"),
]  # fmt: skip


@pytest.mark.parametrize(("call", "message"), BAD_BODIES)
def test_bad_command_bodies(call, message):
    with pytest.raises(ControlError, match=message):
        call()


def test_utc_time_rejects_impossible_times():
    with pytest.raises(SyncError, match="time of day must be"):
        UtcTime(2024, 1, 1, 24, 0, 0)
    with pytest.raises(SyncError, match="year must be 2000 to 2255, got 1999"):
        UtcTime(1999, 1, 1, 0, 0, 0)


# --- the client against the fake sensor ----------------------------------------------------------


def synthetic_payloads(n: int, start_ns: int = 1_000_000_000) -> np.ndarray:
    xyz = np.tile([[20.0, 1.0, -0.5]], (n * 96, 1))
    samples = cartesian_samples(2, xyz, np.full(n * 96, 40, np.uint8), np.full(n * 96, 0x10))
    stamps = (start_ns + np.arange(n, dtype=np.int64) * 399_360).astype(np.uint64)
    return encode_packets(2, samples, stamps)


@pytest.fixture
def fake():
    with FakeTele15(ReplayPackets.from_payloads(synthetic_payloads(8), 50_000)) as f:
        yield f


def client(fake, **kw) -> c.LidarControl:
    kw.setdefault("timeout_s", 0.3)
    return c.LidarControl(lidar_port=fake.address[1], **kw)


def wait_for(predicate, timeout_s: float = 3.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_connect_heartbeat_sampling_set_utc_disconnect(fake):
    with client(fake, heartbeat_interval_s=0.05) as ctl:
        ctl.connect("127.0.0.1", "127.0.0.1", data_port=40001, cmd_port=0, sensor_port=40002)
        assert ctl.connected
        assert fake.handshake == c.HandshakeRequest(
            "127.0.0.1", 40001, ctl.handshake.cmd_port, 40002
        )
        assert ctl.handshake.cmd_port != 0
        ack = ctl.heartbeat()
        status = int.from_bytes(fake.packets.payloads[0][4:8], "little")
        assert ack == c.HeartbeatAck(0, c.WorkState.NORMAL, 0, status)
        assert wait_for(lambda: ctl.heartbeats_acked >= 2)
        ctl.start_sampling()
        assert fake.sampling
        ctl.set_utc(UtcTime(2024, 9, 17, 15, 47, 55))
        assert fake.utc_request == c.SetUtcRequest(2024, 9, 17, 15, 2_875_000_000)
        ctl.stop_sampling()
        assert not fake.sampling
        ctl.disconnect()
        assert not ctl.connected and not fake.connected
    assert fake.stats.commands["disconnect"] == 1
    assert fake.stats.commands["heartbeat"] >= 3


def test_discover_finds_the_broadcast_on_loopback():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # a free port for the broadcasts
    packets = ReplayPackets.from_payloads(synthetic_payloads(2))
    with FakeTele15(packets, broadcast_port=port, broadcast_interval_s=0.05) as fake:
        found = c.discover(3.0, bind_ip="127.0.0.1", port=port)
    assert found == c.DiscoveredLidar("127.0.0.1", fake.address[1], fake.info)
    assert found.info.broadcast_code == "FAKETELE1500001" and found.info.dev_type == 2


def test_discover_times_out_with_a_clear_message():
    with pytest.raises(ControlError, match=r"no LiDAR broadcast on 127.0.0.1:\d+ within 0.1 s"):
        c.discover(0.1, bind_ip="127.0.0.1", port=0)


def test_no_answer_gives_up_after_the_retries():
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))
    try:
        ctl = c.LidarControl(lidar_port=silent.getsockname()[1], timeout_s=0.05, retries=2)
        with pytest.raises(ControlError, match=r"no ACK to handshake from 127.0.0.1:\d+ after 2 tries of 0.05 s"):  # fmt: skip
            ctl.connect("127.0.0.1", "127.0.0.1", cmd_port=0)
        assert not ctl.connected
        received = 0
        silent.settimeout(0.5)
        while received < 2:
            data, _ = silent.recvfrom(2048)
            assert c.decode_frame(data).command == c.HANDSHAKE
            received += 1
    finally:
        silent.close()


def test_requests_need_a_connection():
    with pytest.raises(ControlError, match="cannot send start/stop sampling: not connected"):
        c.LidarControl().start_sampling()


def raw_request(fake, frame: bytes) -> c.Frame:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        s.settimeout(1.0)
        s.sendto(frame, fake.address)
        return c.decode_frame(s.recvfrom(2048)[0])


def test_fake_refuses_commands_before_handshake_and_non_loopback_hosts(fake):
    ack = raw_request(fake, c.sampling_frame(True, 5))
    assert (ack.cmd_type, ack.seq, ack.command) == (c.CmdType.ACK, 5, c.SAMPLING)
    assert c.GenericAck.unpack(ack.data).ret_code == c.RET_FAIL
    # Nothing is ever sent to a non-loopback address: the handshake itself is refused.
    ack = raw_request(fake, c.handshake_frame(c.HandshakeRequest("10.1.2.3", 1, 2, 3), 6))
    assert c.GenericAck.unpack(ack.data).ret_code == c.RET_FAIL
    assert not fake.connected


def test_fake_answers_unknown_commands_with_failure(fake):
    ack = raw_request(fake, c.Frame(c.CmdType.CMD, 9, 1, 0x55).encode())
    assert (ack.seq, ack.command) == (9, (1, 0x55))
    assert c.GenericAck.unpack(ack.data).ret_code == c.RET_FAIL


def test_refused_handshake_is_a_control_error(fake):
    # Bound to the wildcard address, the client announces 0.0.0.0: not loopback, so refused.
    with client(fake) as ctl:
        with pytest.raises(ControlError, match="LiDAR refused handshake: ret_code 1, expected 0"):
            ctl.connect("127.0.0.1", "0.0.0.0", cmd_port=0)
        assert not ctl.connected


def test_fake_ignores_bad_frames_and_drops_the_link_without_heartbeats():
    packets = ReplayPackets.from_payloads(synthetic_payloads(4), 50_000)
    with FakeTele15(packets, heartbeat_timeout_s=0.5) as fake:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(HEARTBEAT_SEQ0[:-1] + b"\0", fake.address)
        assert wait_for(lambda: fake.stats.bad_frames == 1)
        # heartbeat_interval_s far above the fake's timeout: the link drops.
        with client(fake, heartbeat_interval_s=60.0) as ctl:
            ctl.connect("127.0.0.1", "127.0.0.1", cmd_port=0)
            ctl.start_sampling()
            assert fake.sampling
            assert wait_for(lambda: not fake.connected)
            assert not fake.sampling
