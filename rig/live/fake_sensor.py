"""A fake Livox Tele-15 on loopback: the real SDK-1 control protocol and data stream over UDP.

`FakeTele15` is a working sensor stand-in for tests and demos, not a mock: it broadcasts its
discovery message, answers handshake, heartbeat, start/stop sampling, set-UTC and disconnect
frames on its command socket, and while sampling sends point datagrams to the handshaken data
port and IMU datagrams to the sensor port, from two source ports as the real sensor does (60001
and 60003 there; free ports here by default).

What it streams is a `ReplayPackets`: the payloads of a real capture at their original spacing
(`ReplayPackets.from_capture`), or any payloads the caller builds (`from_payloads`, e.g. with
`rig.livox.encode_packets`). The replay loops; each later pass shifts the stamps by the length of
the capture so that time keeps running forward. After a set-UTC command the packets switch to
timestamp type 3 (the GPS UTC struct, `rig.timebase.ns_to_gps_stamp`) counted from the UTC it was
given, and the status word reports GPS sync, as a real sensor does once its PPS and RMC arrive.

Safety: the fake only ever sends to 127.0.0.0/8. A handshake naming another host address is
refused (ret_code 1), and other targets raise ControlError.
"""

from __future__ import annotations

import contextlib
import dataclasses
import ipaddress
import os
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rig.errors import ControlError, FormatError
from rig.live.protocol import (
    DISCONNECT,
    HANDSHAKE,
    HEARTBEAT,
    RET_FAIL,
    RET_SUCCESS,
    SAMPLING,
    SET_UTC,
    BroadcastInfo,
    CmdType,
    HandshakeRequest,
    HeartbeatAck,
    SamplingRequest,
    SetUtcRequest,
    WorkState,
    broadcast_frame,
    decode_frame,
    generic_ack_frame,
    heartbeat_ack_frame,
)
from rig.livox import (
    DEVICE_TYPE_TELE15,
    HEADER_DTYPE,
    HEADER_SIZE,
    LidarStatus,
    TimestampType,
    stamps_to_ns,
)
from rig.recording import PcapReader
from rig.timebase import ns_to_gps_stamp

TELE15_PACKET_SPACING_NS = 96 * 4_160  # median spacing of the real capture's point packets
FAKE_BROADCAST_CODE = "FAKETELE1500001"  # 14-character "serial" + suffix 1, like a real code
TIME_SYNC_GPS = 2  # LidarStatus.time_sync_status


def _check_loopback(ip: str, what: str) -> None:
    try:
        ok = ipaddress.IPv4Address(ip).is_loopback
    except ValueError:
        ok = False
    if not ok:
        raise ControlError(f"the fake LiDAR only sends to loopback addresses; {what} is {ip!r}")


@dataclass(frozen=True)
class ReplayPackets:
    """Datagrams to stream. times_ns: (n,) int64 send time of each, from 0, non-decreasing.
    period_ns: length of one pass (the next pass starts at times_ns + period_ns)."""

    payloads: tuple[bytes, ...]
    times_ns: np.ndarray
    period_ns: int

    def __post_init__(self) -> None:
        if not self.payloads:
            raise ControlError("the fake LiDAR needs at least one payload to stream")
        if len(self.times_ns) != len(self.payloads):
            raise ControlError(
                f"expected one send time per payload, got {len(self.times_ns)} times "
                f"for {len(self.payloads)} payloads"
            )
        if any(len(p) < HEADER_SIZE for p in self.payloads):
            raise ControlError("every payload needs the 18-byte Livox header")

    @staticmethod
    def from_payloads(
        payloads: Sequence[bytes] | np.ndarray, spacing_ns: int = TELE15_PACKET_SPACING_NS
    ) -> ReplayPackets:
        """Payloads (bytes, or an (n, size) uint8 array as from `encode_packets`) sent one every
        `spacing_ns`."""
        rows = [bytes(p) for p in payloads]
        times = np.arange(len(rows), dtype=np.int64) * int(spacing_ns)
        return ReplayPackets(tuple(rows), times, len(rows) * int(spacing_ns))

    @staticmethod
    def from_capture(path: str | os.PathLike, *, port: int | None = None) -> ReplayPackets:
        """The Livox datagrams of a pcap/pcapng capture (read with `rig.recording.PcapReader`) at their
        capture spacing. port: keep only datagrams to this UDP port (None: every Livox datagram)."""
        payloads: list[bytes] = []
        stamps: list[np.ndarray] = []
        for chunk in PcapReader(path, port=port).datagram_chunks():
            payloads.extend(chunk.payloads())
            stamps.append(chunk.capture_ns)
        if not payloads:
            raise FormatError(f"no Livox datagrams in {os.fspath(path)!r}")
        t = np.concatenate(stamps).astype(np.int64)
        t = np.maximum.accumulate(t - t[0])  # capture clocks may step back a hair
        spacing = int(np.median(np.diff(t))) if len(t) > 1 else TELE15_PACKET_SPACING_NS
        return ReplayPackets(tuple(payloads), t, int(t[-1]) + max(spacing, 1))


@dataclass
class FakeStats:
    """What the fake did: datagrams sent, commands answered by name, bad frames ignored."""

    packets_sent: int = 0
    bytes_sent: int = 0
    broadcasts: int = 0
    commands: dict[str, int] = dataclasses.field(default_factory=dict)
    bad_frames: int = 0


class FakeTele15:
    """A fake Tele-15 on `host` (127.0.0.1). cmd_port 0 picks a free port (see `.address`).

    broadcast_port: where discovery broadcasts go (to 127.0.0.1), None for no broadcasts.
    heartbeat_timeout_s: drop the link when no heartbeat arrives for this long (a real sensor
    does); None never drops it. stream_to: (ip, port) to stream to right away without any
    handshake (for listen-only recording). keep_sent: remember every datagram sent (`.sent`).
    """

    def __init__(
        self,
        packets: ReplayPackets,
        *,
        host: str = "127.0.0.1",
        cmd_port: int = 0,
        broadcast_code: str = FAKE_BROADCAST_CODE,
        broadcast_port: int | None = None,
        broadcast_interval_s: float = 1.0,
        heartbeat_timeout_s: float | None = None,
        stream_to: tuple[str, int] | None = None,
        loop: bool = True,
        keep_sent: bool = False,
    ) -> None:
        _check_loopback(host, "the bind address")
        if stream_to is not None:
            _check_loopback(stream_to[0], "the stream target")
        self.packets = packets
        self.info = BroadcastInfo(broadcast_code, DEVICE_TYPE_TELE15)
        self.broadcast_port = broadcast_port
        self.broadcast_interval_s = broadcast_interval_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.loop = loop
        self.keep_sent = keep_sent
        self.sent: list[bytes] = []
        self.stats = FakeStats()
        self.handshake: HandshakeRequest | None = None
        self.utc_request: SetUtcRequest | None = None
        # The sensor clock: packet i of pass `lap` is stamped stamps[i] + lap * stamp_period;
        # after a set-UTC, UTC = sensor clock + _utc_offset.
        self._stamps, self._stamp_period = _sensor_clock(packets.payloads)
        self._utc_offset: int | None = None
        self._last_sensor: tuple[int, int] | None = None  # (sensor ns, monotonic ns) last sent
        self._stream_to = stream_to
        self._cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._points = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._imu = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._cmd.bind((host, cmd_port))
            self._points.bind((host, 0))
            self._imu.bind((host, 0))
        except OSError as err:
            self._close_sockets()
            raise ControlError(f"the fake LiDAR cannot bind {host}:{cmd_port}: {err}") from err
        self._cmd.settimeout(0.02)
        self.address: tuple[str, int] = self._cmd.getsockname()
        self.point_source: tuple[str, int] = self._points.getsockname()
        self.imu_source: tuple[str, int] = self._imu.getsockname()
        self._status = _first_status(packets.payloads)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sampling = threading.Event()
        self._threads: list[threading.Thread] = []
        self._last_heartbeat = 0.0
        self._seq = 0
        self._stream_targets: tuple[tuple[str, int], tuple[str, int]] | None = None

    # -- lifecycle

    def start(self) -> FakeTele15:
        if self._threads:
            return self
        self._stop.clear()
        if self._stream_to is not None:
            self._stream_targets = (self._stream_to, self._stream_to)
            self._sampling.set()
        for target, name in (
            (self._control_loop, "fake-tele15-cmd"),
            (self._stream_loop, "fake-tele15-data"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self) -> None:
        self._stop.set()
        self._sampling.clear()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads = []
        self._close_sockets()

    def __enter__(self) -> FakeTele15:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def sampling(self) -> bool:
        return self._sampling.is_set()

    @property
    def connected(self) -> bool:
        return self.handshake is not None

    def _close_sockets(self) -> None:
        for s in (self._cmd, self._points, self._imu):
            s.close()

    # -- control

    def _control_loop(self) -> None:
        next_broadcast = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if self.broadcast_port is not None and not self.connected and now >= next_broadcast:
                frame = broadcast_frame(self.info, self._next_seq())
                with contextlib.suppress(OSError):  # nobody listening
                    self._cmd.sendto(frame, ("127.0.0.1", self.broadcast_port))
                self.stats.broadcasts += 1
                next_broadcast = now + self.broadcast_interval_s
            if (
                self.heartbeat_timeout_s is not None
                and self.connected
                and now - self._last_heartbeat > self.heartbeat_timeout_s
            ):
                self._drop_link()
            try:
                data, addr = self._cmd.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            self._handle(data, addr)

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFF
        return self._seq

    def _count(self, name: str) -> None:
        self.stats.commands[name] = self.stats.commands.get(name, 0) + 1

    def _handle(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            frame = decode_frame(data)
        except ControlError:
            self.stats.bad_frames += 1
            return
        if frame.cmd_type != CmdType.CMD:
            return
        cmd, seq = frame.command, frame.seq
        try:
            if cmd == HANDSHAKE:
                self._count("handshake")
                reply = generic_ack_frame(cmd, seq, self._on_handshake(frame.data))
            elif not self.connected:
                self._count("refused")
                reply = generic_ack_frame(cmd, seq, RET_FAIL)  # no link: a real sensor refuses
            elif cmd == HEARTBEAT:
                self._count("heartbeat")
                self._last_heartbeat = time.monotonic()
                state = WorkState.NORMAL
                reply = heartbeat_ack_frame(HeartbeatAck(RET_SUCCESS, state, 0, self._status), seq)
            elif cmd == SAMPLING:
                start = SamplingRequest.unpack(frame.data).start
                self._count("start sampling" if start else "stop sampling")
                if start:
                    self._sampling.set()
                else:
                    self._sampling.clear()
                reply = generic_ack_frame(cmd, seq, RET_SUCCESS)
            elif cmd == SET_UTC:
                self._count("set UTC")
                req = SetUtcRequest.unpack(frame.data)
                with self._lock:
                    self.utc_request = req
                    now = time.monotonic_ns()
                    if self._last_sensor is None:
                        sensor_now = int(self._stamps[0])
                    else:
                        sensor_now = self._last_sensor[0] + now - self._last_sensor[1]
                    self._utc_offset = req.to_ns() - sensor_now
                    status = LidarStatus.from_word(self._status)
                    self._status = dataclasses.replace(
                        status, time_sync_status=TIME_SYNC_GPS
                    ).to_word()
                reply = generic_ack_frame(cmd, seq, RET_SUCCESS)
            elif cmd == DISCONNECT:
                self._count("disconnect")
                reply = generic_ack_frame(cmd, seq, RET_SUCCESS)
                self._drop_link()
            else:
                self._count("unknown")
                reply = generic_ack_frame(cmd, seq, RET_FAIL)
        except ControlError:
            self.stats.bad_frames += 1
            reply = generic_ack_frame(cmd, seq, RET_FAIL)
        with contextlib.suppress(OSError):  # the host went away; it retries or gives up
            self._cmd.sendto(reply, addr)

    def _on_handshake(self, data: bytes) -> int:
        req = HandshakeRequest.unpack(data)
        try:
            _check_loopback(req.host_ip, "the handshake's host address")
        except ControlError:
            return RET_FAIL
        with self._lock:
            self.handshake = req
            self._stream_targets = ((req.host_ip, req.data_port), (req.host_ip, req.sensor_port))
        self._last_heartbeat = time.monotonic()
        return RET_SUCCESS

    def _drop_link(self) -> None:
        self._sampling.clear()
        with self._lock:
            self.handshake = None
            if self._stream_to is None:
                self._stream_targets = None

    # -- data

    def _stream_loop(self) -> None:
        pk = self.packets
        times = pk.times_ns.tolist()
        payloads = pk.payloads
        n = len(payloads)
        i, lap = 0, 0
        while not self._stop.is_set():
            if not self._sampling.wait(0.02):
                continue
            # Resume where the last sampling stopped, so the stamps keep running forward.
            t0 = time.monotonic_ns() - (lap * pk.period_ns + times[i])
            while self._sampling.is_set() and not self._stop.is_set():
                due = t0 + lap * pk.period_ns + times[i]
                now = time.monotonic_ns()
                if due > now:
                    time.sleep(min((due - now) / 1e9, 0.02))
                    continue
                self._send(i, lap)
                i += 1
                if i == n:
                    if not self.loop:
                        self._sampling.clear()
                        break
                    i, lap = 0, lap + 1

    def _send(self, i: int, lap: int) -> None:
        payload = self.packets.payloads[i]
        sensor_ns = int(self._stamps[i]) + lap * self._stamp_period
        with self._lock:
            targets, offset, status = self._stream_targets, self._utc_offset, self._status
            self._last_sensor = (sensor_ns, time.monotonic_ns())
        if targets is None:
            return
        if offset is not None or lap:
            payload = _restamp(payload, sensor_ns, offset, status)
        is_imu = payload[9] == 6
        sock, target = (self._imu, targets[1]) if is_imu else (self._points, targets[0])
        try:
            sock.sendto(payload, target)
        except OSError:
            return  # nobody listening (ICMP port unreachable) is not an error for a sensor
        self.stats.packets_sent += 1
        self.stats.bytes_sent += len(payload)
        if self.keep_sent:
            self.sent.append(payload)


def _restamp(payload: bytes, sensor_ns: int, utc_offset: int | None, status: int) -> bytes:
    """The payload stamped `sensor_ns` on its own clock, or in UTC (type 3) once synchronised."""
    out = bytearray(payload)
    tt = out[8]
    if utc_offset is not None:
        tt = out[8] = TimestampType.GPS
        out[4:8] = status.to_bytes(4, "little")
        ns = sensor_ns + utc_offset
    else:
        ns = sensor_ns
    if tt == TimestampType.GPS:
        stamp = int(ns_to_gps_stamp(ns)[0])
    else:
        stamp = ns & 0xFFFF_FFFF_FFFF_FFFF
    out[10:18] = stamp.to_bytes(8, "little")
    return bytes(out)


def _sensor_clock(payloads: Sequence[bytes]) -> tuple[np.ndarray, int]:
    """Each payload's stamp in ns, and the stamp shift from one replay pass to the next: the
    stamp span of the point packets plus their median spacing (IMU packets follow the points)."""
    head = np.frombuffer(b"".join(p[:HEADER_SIZE] for p in payloads), HEADER_DTYPE)
    stamps = stamps_to_ns(head["timestamp"], head["timestamp_type"])
    points = stamps[head["data_type"] != 6]
    ref = points if len(points) else stamps
    spacing = int(np.median(np.diff(ref))) if len(ref) > 1 else TELE15_PACKET_SPACING_NS
    return stamps, int(ref.max() - ref.min()) + max(spacing, 1)


def _first_status(payloads: Sequence[bytes]) -> int:
    """The status word the replayed packets carry (the heartbeat reports it)."""
    return int.from_bytes(payloads[0][4:8], "little")
