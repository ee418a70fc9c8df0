"""The SDK-1 control protocol on the wire: CRCs against published frames, every command's round
trip, every malformed frame and command body."""

from __future__ import annotations

import struct
from datetime import UTC, datetime

import pytest

from rig.errors import ControlError
from rig.live import protocol as p
from rig.timebase import UtcTime
from tests.rig.live.conftest import HEARTBEAT_SEQ0

# Published frames (facts, from the Livox reference notes and OpenPyLivox's comments/constants).
SET_UTC_2020_09_10_1715 = bytes.fromhex("AA0117000000006439010A14090A1100E9A435D0337994")
HANDSHAKE_192_168_1_33 = bytes.fromhex("aa011900000000dc580001c0a8012152c351c352c363925b8b")


def reframe(buf: bytes, *, pre: bytes | None = None, fix_crc16=True, fix_crc32=True) -> bytes:
    """A frame with its preamble replaced and the CRCs recomputed, to corrupt one thing at once."""
    b = bytearray(buf)
    if pre is not None:
        b[: len(pre)] = pre
    if fix_crc16:
        b[7:9] = struct.pack("<H", p.crc16(bytes(b[:7])))
    if fix_crc32:
        b[-4:] = struct.pack("<I", p.crc32(bytes(b[:-4])))
    return bytes(b)


def test_set_utc_test_vector_reproduced_exactly():
    utc = UtcTime(2020, 9, 10, 17, 15, 0)
    assert utc.microsecond_of_hour == 900_000_000
    assert p.set_utc_frame(p.SetUtcRequest.of(utc), seq=0) == SET_UTC_2020_09_10_1715
    assert p.crc16(SET_UTC_2020_09_10_1715[:7]) == 0x3964
    assert p.crc32(SET_UTC_2020_09_10_1715[:-4]) == 0x947933D0


def test_handshake_and_heartbeat_frames_match_published_bytes():
    req = p.HandshakeRequest("192.168.1.33", data_port=50002, cmd_port=50001, sensor_port=50002)
    assert p.handshake_frame(req, seq=0) == HANDSHAKE_192_168_1_33
    assert p.heartbeat_frame(seq=0) == HEARTBEAT_SEQ0
    frame = p.decode_frame(HANDSHAKE_192_168_1_33)
    assert frame.command == p.HANDSHAKE and frame.cmd_type == p.CmdType.CMD
    assert p.HandshakeRequest.unpack(frame.data) == req


def test_crc16_differs_from_the_standard_seed():
    # The seed matters: MCRF4XX proper starts from 0xFFFF.
    assert p.crc16(b"123456789", seed=0xFFFF) == 0x6F91  # the catalogue check value
    assert p.crc16(b"123456789") != 0x6F91


ROUND_TRIPS = [
    (p.BroadcastInfo("3WEDH7600101621", 3), p.broadcast_frame, p.CmdType.MSG, p.BROADCAST),
    (p.HandshakeRequest("127.0.0.1", 56001, 55501, 56002), p.handshake_frame, p.CmdType.CMD, p.HANDSHAKE),
    (p.SamplingRequest(True), lambda r, s: p.sampling_frame(r.start, s), p.CmdType.CMD, p.SAMPLING),
    (p.SamplingRequest(False), lambda r, s: p.sampling_frame(r.start, s), p.CmdType.CMD, p.SAMPLING),
    (p.SetUtcRequest(2031, 12, 31, 23, 3_599_000_000), p.set_utc_frame, p.CmdType.CMD, p.SET_UTC),
    (p.HeartbeatAck(0, p.WorkState.NORMAL, 1, 0x40006840), p.heartbeat_ack_frame, p.CmdType.ACK, p.HEARTBEAT),
    (p.GenericAck(1), lambda r, s: p.generic_ack_frame(p.SET_UTC, s, r.ret_code), p.CmdType.ACK, p.SET_UTC),
]  # fmt: skip


@pytest.mark.parametrize(("record", "build", "cmd_type", "command"), ROUND_TRIPS)
def test_every_command_round_trips(record, build, cmd_type, command):
    buf = build(record, 0xBEEF)
    frame = p.decode_frame(buf)
    assert (frame.cmd_type, frame.seq, frame.command) == (cmd_type, 0xBEEF, command)
    assert len(buf) == p.MIN_FRAME_SIZE + record.SIZE
    assert type(record).unpack(frame.data) == record
    assert frame.encode() == buf


@pytest.mark.parametrize(
    "buf",
    [p.heartbeat_frame(7), p.disconnect_frame(65535)],
)
def test_commands_without_body_round_trip(buf):
    frame = p.decode_frame(buf)
    assert frame.data == b"" and len(buf) == p.MIN_FRAME_SIZE
    assert frame.encode() == buf


def test_broadcast_body_layout():
    data = p.BroadcastInfo("0TFDFCE00502151", 2).pack()
    assert data == b"0TFDFCE00502151\0" + b"\x02\x00\x00"


def test_set_utc_request_fields_round_trip_through_ns():
    req = p.SetUtcRequest(2024, 2, 29, 23, 1_234_567_890)
    assert p.SetUtcRequest.unpack(req.pack()) == req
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
        p.decode_frame(buf)


BAD_BODIES = [
    (lambda: p.HandshakeRequest.unpack(b"\0" * 9), "handshake request needs 10 data bytes, found 9"),
    (lambda: p.HeartbeatAck.unpack(b"\0" * 8), "heartbeat ACK needs 7 data bytes, found 8"),
    (lambda: p.BroadcastInfo.unpack(b"\0" * 18), "broadcast message needs 19 data bytes, found 18"),
    (lambda: p.SamplingRequest.unpack(b"\x02"), "sample_ctrl must be 0 .* found 2"),
    (lambda: p.GenericAck.unpack(b""), "ACK needs at least 1 data byte"),
    (lambda: p.SetUtcRequest.unpack(bytes([20, 13, 1, 0, 0, 0, 0, 0])), "month must be 1 to 12, got 13"),
    (lambda: p.SetUtcRequest.unpack(bytes([21, 2, 29, 0, 0, 0, 0, 0])), "day must be 1 to 28"),
    (lambda: p.SetUtcRequest.unpack(bytes([20, 1, 1, 0]) + struct.pack("<I", 3_600_000_000)),
     "microsecond must be below 3600000000"),
    (lambda: p.HandshakeRequest("localhost-ish", 1, 2, 3).pack(), "expected an IPv4 address"),
    (lambda: p.HandshakeRequest("127.0.0.1", 0, 2, 3).pack(), "data_port must be 1 to 65535, got 0"),
    (lambda: p.BroadcastInfo("X" * 16).pack(), "at most 15 characters, got 16"),
    (lambda: p.ControlFrame(p.CmdType.CMD, 70000, 0, 3).encode(), "sequence number must be 0 to 65535"),
    (lambda: p.ControlFrame(p.CmdType.CMD, 0, 0, 3, b"\0" * 1386).encode(), "1401 bytes exceeds the 1400"),
]  # fmt: skip


@pytest.mark.parametrize(("call", "message"), BAD_BODIES)
def test_bad_command_bodies(call, message):
    with pytest.raises(ControlError, match=message):
        call()
