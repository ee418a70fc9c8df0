"""The Livox SDK-1 control protocol on the wire: frames, CRCs, command bodies and frame builders.

A control frame is, little-endian throughout:

    sof 0xAA | version 1 | u16 length | u8 cmd_type | u16 seq | u16 CRC16 | cmd_set | cmd_id | data | u32 CRC32

`length` counts the whole frame. CRC16 (CRC-16/MCRF4XX polynomial, seed 0x4C49) covers the 7 bytes
before it; CRC32 (the zlib CRC-32, seed 0x564F580A) covers everything before it. cmd_type is 0 for a
command, 1 for its acknowledgement (same seq, cmd_set and cmd_id) and 2 for an unsolicited message
such as the LiDAR's discovery broadcast.

The host finds a LiDAR by its broadcasts to UDP port 55000, sends commands to the LiDAR's port
65000 from its own command port, and keeps the link alive with a heartbeat at 1 Hz
(`rig.live.control.LidarControl`).
"""

from __future__ import annotations

import calendar
import socket
import struct
import zlib
from dataclasses import dataclass
from enum import IntEnum

from rig.errors import ControlError, SyncError
from rig.livox import DEVICE_TYPE_TELE15
from rig.timebase import UtcTime

SOF = 0xAA
CONTROL_VERSION = 1  # the version byte of every control frame
PREAMBLE_SIZE = 7  # the bytes CRC16 covers
FRAME_HEADER_SIZE = 9  # preamble + CRC16
MIN_FRAME_SIZE = FRAME_HEADER_SIZE + 2 + 4  # cmd_set, cmd_id, CRC32
MAX_FRAME_SIZE = 1400
CRC16_SEED = 0x4C49
CRC32_SEED = 0x564F580A

# Default ports (Livox-SDK): the LiDAR listens on 65000 and broadcasts to host port 55000; the SDK
# gives host device n the command port 55500 + n and the data (and IMU) port 56000 + n.
LIDAR_CMD_PORT = 65000
BROADCAST_PORT = 55000
HOST_CMD_PORT = 55501
HOST_DATA_PORT = 56001

BROADCAST_CODE_SIZE = 16

_PREAMBLE = struct.Struct("<BBHBH")
_CRC16_STRUCT = struct.Struct("<H")
_CRC32_STRUCT = struct.Struct("<I")


class CmdType(IntEnum):
    CMD = 0
    ACK = 1
    MSG = 2


class CmdSet(IntEnum):
    GENERAL = 0
    LIDAR = 1
    HUB = 2


class GeneralCmd(IntEnum):
    BROADCAST = 0x00
    HANDSHAKE = 0x01
    DEVICE_INFO = 0x02
    HEARTBEAT = 0x03
    SAMPLING = 0x04
    COORDINATE_SYSTEM = 0x05
    DISCONNECT = 0x06
    ABNORMAL_STATUS = 0x07


class LidarCmd(IntEnum):
    SET_UTC = 0x0A


class WorkState(IntEnum):
    """LiDAR working state, as the heartbeat ACK reports it."""

    INIT = 0
    NORMAL = 1
    POWER_SAVING = 2
    STANDBY = 3
    ERROR = 4


RET_SUCCESS = 0
RET_FAIL = 1


# --- CRCs ----------------------------------------------------------------------------------------


def _crc16_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0x8408 if crc & 1 else crc >> 1  # 0x1021 reflected
        table.append(crc)
    return tuple(table)


_CRC16_TABLE = _crc16_table()


def crc16(data: bytes, seed: int = CRC16_SEED) -> int:
    """CRC-16/MCRF4XX (reflected 0x1021, no final xor) started from `seed`."""
    crc = seed
    for b in data:
        crc = (crc >> 8) ^ _CRC16_TABLE[(crc ^ b) & 0xFF]
    return crc


def crc32(data: bytes, seed: int = CRC32_SEED) -> int:
    """The zlib CRC-32 continued from `seed` (Livox's CRC32 is zlib's with this start value)."""
    return zlib.crc32(data, seed)


# --- frames --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ControlFrame:
    """One control frame. data: the command body after cmd_set and cmd_id."""

    cmd_type: CmdType
    seq: int
    cmd_set: int
    cmd_id: int
    data: bytes = b""

    def encode(self) -> bytes:
        length = MIN_FRAME_SIZE + len(self.data)
        if length > MAX_FRAME_SIZE:
            raise ControlError(
                f"control frame of {length} bytes exceeds the {MAX_FRAME_SIZE}-byte maximum"
            )
        if not 0 <= self.seq <= 0xFFFF:
            raise ControlError(f"sequence number must be 0 to 65535, got {self.seq}")
        pre = _PREAMBLE.pack(SOF, CONTROL_VERSION, length, int(self.cmd_type), self.seq)
        body = pre + _CRC16_STRUCT.pack(crc16(pre)) + bytes((self.cmd_set, self.cmd_id)) + self.data
        return body + _CRC32_STRUCT.pack(crc32(body))

    @property
    def command(self) -> tuple[int, int]:
        return (self.cmd_set, self.cmd_id)


def decode_frame(buf: bytes) -> ControlFrame:
    """Parse one control frame (one UDP datagram); ControlError if it is malformed."""
    buf = bytes(buf)
    if len(buf) < FRAME_HEADER_SIZE:
        raise ControlError(
            f"truncated control frame: {len(buf)} bytes, expected at least {MIN_FRAME_SIZE}"
        )
    sof, version, length, cmd_type, seq = _PREAMBLE.unpack_from(buf)
    if sof != SOF:
        raise ControlError(f"expected start of frame 0xAA, found 0x{sof:02X} (at byte 0)")
    if version != CONTROL_VERSION:
        raise ControlError(f"expected control protocol version 1, found {version} (at byte 1)")
    (crc_found,) = _CRC16_STRUCT.unpack_from(buf, PREAMBLE_SIZE)
    crc_want = crc16(buf[:PREAMBLE_SIZE])
    if crc_found != crc_want:
        raise ControlError(
            f"preamble CRC16 mismatch: frame says 0x{crc_found:04X}, computed 0x{crc_want:04X} "
            f"(at byte {PREAMBLE_SIZE})"
        )
    if not MIN_FRAME_SIZE <= length <= MAX_FRAME_SIZE:
        raise ControlError(
            f"control frame length field {length} is outside {MIN_FRAME_SIZE}..{MAX_FRAME_SIZE} "
            "(at byte 2)"
        )
    if len(buf) < length:
        raise ControlError(
            f"truncated control frame: length field says {length} bytes, found {len(buf)}"
        )
    if len(buf) > length:
        raise ControlError(
            f"control frame length field says {length} bytes, but the datagram has {len(buf)}"
        )
    if cmd_type not in CmdType._value2member_map_:
        raise ControlError(
            f"expected cmd_type 0 (CMD), 1 (ACK) or 2 (MSG), found {cmd_type} (at byte 4)"
        )
    (crc_found,) = _CRC32_STRUCT.unpack_from(buf, length - 4)
    crc_want = crc32(buf[: length - 4])
    if crc_found != crc_want:
        raise ControlError(
            f"frame CRC32 mismatch: frame says 0x{crc_found:08X}, computed 0x{crc_want:08X} "
            f"(at byte {length - 4})"
        )
    return ControlFrame(CmdType(cmd_type), seq, buf[9], buf[10], buf[11 : length - 4])


# --- command bodies ------------------------------------------------------------------------------


def _need(name: str, data: bytes, size: int) -> None:
    if len(data) != size:
        raise ControlError(f"{name} needs {size} data bytes, found {len(data)}")


@dataclass(frozen=True)
class BroadcastInfo:
    """The discovery broadcast's body: broadcast code (15 characters, the serial number plus a
    suffix) and device type (2 = Tele-15)."""

    broadcast_code: str
    dev_type: int = DEVICE_TYPE_TELE15

    SIZE = BROADCAST_CODE_SIZE + 3  # char[16] code, u8 dev_type, u16 reserved

    def pack(self) -> bytes:
        code = self.broadcast_code.encode("ascii")
        if len(code) >= BROADCAST_CODE_SIZE:
            raise ControlError(
                f"broadcast code holds at most 15 characters, got {len(code)}: {self.broadcast_code!r}"
            )
        return code.ljust(BROADCAST_CODE_SIZE, b"\0") + struct.pack("<BH", self.dev_type, 0)

    @staticmethod
    def unpack(data: bytes) -> BroadcastInfo:
        _need("broadcast message", data, BroadcastInfo.SIZE)
        code = data[:BROADCAST_CODE_SIZE].split(b"\0", 1)[0]
        try:
            text = code.decode("ascii")
        except UnicodeDecodeError as err:
            raise ControlError(f"broadcast code is not ASCII: {code!r}") from err
        return BroadcastInfo(text, data[BROADCAST_CODE_SIZE])


@dataclass(frozen=True)
class HandshakeRequest:
    """Where the LiDAR should send: host IPv4 address, point data, command and IMU (sensor) ports."""

    host_ip: str
    data_port: int
    cmd_port: int
    sensor_port: int

    SIZE = 10

    def pack(self) -> bytes:
        try:
            ip = socket.inet_aton(self.host_ip)
        except OSError as err:
            raise ControlError(f"expected an IPv4 address, got {self.host_ip!r}") from err
        for name in ("data_port", "cmd_port", "sensor_port"):
            port = getattr(self, name)
            if not 0 < port <= 0xFFFF:
                raise ControlError(f"{name} must be 1 to 65535, got {port}")
        # The address goes in network byte order (the SDK copies an in_addr), the ports in LE.
        return ip + struct.pack("<HHH", self.data_port, self.cmd_port, self.sensor_port)

    @staticmethod
    def unpack(data: bytes) -> HandshakeRequest:
        _need("handshake request", data, HandshakeRequest.SIZE)
        return HandshakeRequest(socket.inet_ntoa(data[:4]), *struct.unpack("<HHH", data[4:]))


@dataclass(frozen=True)
class HeartbeatAck:
    """The heartbeat's answer. ack_msg: the status word (LidarStatus.from_word) in normal states,
    the initialisation progress in percent while work_state is INIT."""

    ret_code: int
    work_state: int
    feature_msg: int
    ack_msg: int

    SIZE = 7

    def pack(self) -> bytes:
        return struct.pack("<BBBI", self.ret_code, self.work_state, self.feature_msg, self.ack_msg)

    @staticmethod
    def unpack(data: bytes) -> HeartbeatAck:
        _need("heartbeat ACK", data, HeartbeatAck.SIZE)
        return HeartbeatAck(*struct.unpack("<BBBI", data))


@dataclass(frozen=True)
class SamplingRequest:
    start: bool

    SIZE = 1

    def pack(self) -> bytes:
        return bytes((1 if self.start else 0,))

    @staticmethod
    def unpack(data: bytes) -> SamplingRequest:
        _need("start/stop sampling request", data, SamplingRequest.SIZE)
        if data[0] > 1:
            raise ControlError(f"sample_ctrl must be 0 (stop) or 1 (start), found {data[0]}")
        return SamplingRequest(data[0] == 1)


@dataclass(frozen=True)
class GenericAck:
    """The answer to most commands: ret_code 0 success, 1 failure."""

    ret_code: int

    SIZE = 1

    def pack(self) -> bytes:
        return bytes((self.ret_code,))

    @staticmethod
    def unpack(data: bytes) -> GenericAck:
        if len(data) < GenericAck.SIZE:
            raise ControlError("ACK needs at least 1 data byte (ret_code), found 0")
        return GenericAck(data[0])


@dataclass(frozen=True)
class SetUtcRequest:
    """The set-UTC command body (cmd set 1, id 0x0A): u8 year - 2000, u8 month, u8 day, u8 hour,
    u32 microseconds since the start of that hour. year: 4 digits here."""

    year: int
    month: int
    day: int
    hour: int
    microsecond: int

    SIZE = 8

    @staticmethod
    def of(utc: UtcTime) -> SetUtcRequest:
        """The request that sets `utc` (whole seconds, as the SDK's RMC parser fills it)."""
        return SetUtcRequest(utc.year, utc.month, utc.day, utc.hour, utc.microsecond_of_hour)

    def pack(self) -> bytes:
        self._check()
        return struct.pack(
            "<BBBBI", self.year - 2000, self.month, self.day, self.hour, self.microsecond
        )

    @staticmethod
    def unpack(data: bytes) -> SetUtcRequest:
        _need("set-UTC request", data, SetUtcRequest.SIZE)
        y, mo, d, h, us = struct.unpack("<BBBBI", data)
        req = SetUtcRequest(2000 + y, mo, d, h, us)
        req._check()
        return req

    def _check(self) -> None:
        if not 0 <= self.microsecond < 3_600_000_000:
            raise ControlError(
                f"set-UTC microsecond must be below 3600000000 (one hour), got {self.microsecond}"
            )
        try:
            UtcTime(self.year, self.month, self.day, self.hour, 0, 0)
        except SyncError as err:
            raise ControlError(f"set-UTC request holds no valid date: {err}") from err

    def to_ns(self) -> int:
        """ns since the Unix epoch."""
        hour_start = calendar.timegm((self.year, self.month, self.day, self.hour, 0, 0))
        return hour_start * 1_000_000_000 + self.microsecond * 1_000


# --- frame builders ------------------------------------------------------------------------------

BROADCAST = (CmdSet.GENERAL, GeneralCmd.BROADCAST)
HANDSHAKE = (CmdSet.GENERAL, GeneralCmd.HANDSHAKE)
HEARTBEAT = (CmdSet.GENERAL, GeneralCmd.HEARTBEAT)
SAMPLING = (CmdSet.GENERAL, GeneralCmd.SAMPLING)
DISCONNECT = (CmdSet.GENERAL, GeneralCmd.DISCONNECT)
SET_UTC = (CmdSet.LIDAR, LidarCmd.SET_UTC)

COMMAND_NAMES: dict[tuple[int, int], str] = {
    BROADCAST: "broadcast",
    HANDSHAKE: "handshake",
    HEARTBEAT: "heartbeat",
    SAMPLING: "start/stop sampling",
    DISCONNECT: "disconnect",
    SET_UTC: "set UTC time",
}


def command_name(command: tuple[int, int]) -> str:
    return COMMAND_NAMES.get(command, f"command set {command[0]} id 0x{command[1]:02X}")


def broadcast_frame(info: BroadcastInfo, seq: int = 0) -> bytes:
    return ControlFrame(CmdType.MSG, seq, *BROADCAST, info.pack()).encode()


def handshake_frame(request: HandshakeRequest, seq: int) -> bytes:
    return ControlFrame(CmdType.CMD, seq, *HANDSHAKE, request.pack()).encode()


def heartbeat_frame(seq: int) -> bytes:
    return ControlFrame(CmdType.CMD, seq, *HEARTBEAT).encode()


def sampling_frame(start: bool, seq: int) -> bytes:
    return ControlFrame(CmdType.CMD, seq, *SAMPLING, SamplingRequest(start).pack()).encode()


def set_utc_frame(request: SetUtcRequest, seq: int) -> bytes:
    return ControlFrame(CmdType.CMD, seq, *SET_UTC, request.pack()).encode()


def disconnect_frame(seq: int) -> bytes:
    return ControlFrame(CmdType.CMD, seq, *DISCONNECT).encode()


def ack_frame(command: tuple[int, int], seq: int, body: bytes) -> bytes:
    """The acknowledgement of `command` with sequence number `seq`."""
    return ControlFrame(CmdType.ACK, seq, command[0], command[1], body).encode()


def heartbeat_ack_frame(ack: HeartbeatAck, seq: int) -> bytes:
    return ack_frame(HEARTBEAT, seq, ack.pack())


def generic_ack_frame(command: tuple[int, int], seq: int, ret_code: int = RET_SUCCESS) -> bytes:
    return ack_frame(command, seq, GenericAck(ret_code).pack())
