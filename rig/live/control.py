"""The host side of the Livox control channel: `discover` a LiDAR, and `LidarControl`, the link
to one LiDAR (handshake, heartbeat, sampling, set-UTC, disconnect) over the wire format of
`rig.live.protocol`. Every port is a parameter, so that tests run against the fake sensor
(`rig.live.fake_sensor`) on ephemeral loopback ports.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from dataclasses import dataclass
from typing import Self

from rig.errors import ControlError
from rig.live.protocol import (
    BROADCAST,
    BROADCAST_PORT,
    DISCONNECT,
    HANDSHAKE,
    HEARTBEAT,
    HOST_CMD_PORT,
    HOST_DATA_PORT,
    LIDAR_CMD_PORT,
    RET_SUCCESS,
    SAMPLING,
    SET_UTC,
    BroadcastInfo,
    CmdType,
    ControlFrame,
    GenericAck,
    HandshakeRequest,
    HeartbeatAck,
    SamplingRequest,
    SetUtcRequest,
    command_name,
    decode_frame,
)
from rig.timebase import UtcTime


@dataclass(frozen=True)
class DiscoveredLidar:
    """A LiDAR seen broadcasting: its address (ip, command port) and broadcast body."""

    ip: str
    port: int
    info: BroadcastInfo


def local_address_towards(ip: str, port: int) -> str:
    """The host address the OS routes to (ip, port) from (a UDP connect sends nothing)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect((ip, port))
        return s.getsockname()[0]


def discover(
    timeout_s: float = 3.0, *, bind_ip: str = "0.0.0.0", port: int = BROADCAST_PORT
) -> DiscoveredLidar:
    """Listen for the first LiDAR broadcast on UDP `port`; ControlError if none within timeout.

    Datagrams that are not broadcast frames are ignored (another program may share the port)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((bind_ip, port))
        except OSError as err:
            raise ControlError(f"cannot listen for broadcasts on {bind_ip}:{port}: {err}") from err
        deadline = time.monotonic() + timeout_s
        ignored = 0
        while (left := deadline - time.monotonic()) > 0:
            sock.settimeout(left)
            try:
                data, (ip, src_port) = sock.recvfrom(2048)
            except TimeoutError:
                break
            try:
                frame = decode_frame(data)
                if frame.cmd_type != CmdType.MSG or frame.command != BROADCAST:
                    raise ControlError("not a broadcast")
                return DiscoveredLidar(ip, src_port, BroadcastInfo.unpack(frame.data))
            except ControlError:
                ignored += 1
        raise ControlError(
            f"no LiDAR broadcast on {bind_ip}:{port} within {timeout_s:g} s "
            f"({ignored} other datagrams ignored)"
        )
    finally:
        sock.close()


class _Pending:
    __slots__ = ("command", "event", "frame")

    def __init__(self, command: tuple[int, int]) -> None:
        self.command = command
        self.event = threading.Event()
        self.frame: ControlFrame | None = None


class LidarControl:
    """Host side of the control channel to one LiDAR.

    `connect` binds the host command socket, handshakes and starts two daemon threads: one reads
    the command socket and hands ACKs to the waiting request by sequence number, one sends the
    heartbeat every `heartbeat_interval_s` (1 Hz, as the SDK does). Requests are retried `retries`
    times, waiting `timeout_s` for the ACK each time.
    """

    def __init__(
        self,
        *,
        lidar_port: int = LIDAR_CMD_PORT,
        broadcast_port: int = BROADCAST_PORT,
        timeout_s: float = 0.5,
        retries: int = 3,
        heartbeat_interval_s: float = 1.0,
    ) -> None:
        self.lidar_port = lidar_port
        self.broadcast_port = broadcast_port
        self.timeout_s = timeout_s
        self.retries = max(1, retries)
        self.heartbeat_interval_s = heartbeat_interval_s
        self.lidar_address: tuple[str, int] | None = None
        self.handshake: HandshakeRequest | None = None
        self.last_heartbeat: HeartbeatAck | None = None
        self.heartbeats_acked = 0
        self.heartbeats_missed = 0
        self.messages = 0  # unsolicited MSG frames from the LiDAR (e.g. abnormal-status pushes)
        self.bad_frames = 0
        self._sock: socket.socket | None = None
        self._seq = 0
        self._pending: dict[int, _Pending] = {}
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self.handshake is not None

    def discover(self, timeout_s: float = 3.0, *, bind_ip: str = "0.0.0.0") -> DiscoveredLidar:
        """Wait for a LiDAR broadcast on this client's broadcast port (see `discover`)."""
        return discover(timeout_s, bind_ip=bind_ip, port=self.broadcast_port)

    def connect(
        self,
        lidar_ip: str,
        host_ip: str,
        data_port: int = HOST_DATA_PORT,
        cmd_port: int = HOST_CMD_PORT,
        sensor_port: int = HOST_DATA_PORT,
        *,
        lidar_port: int | None = None,
    ) -> None:
        """Bind the host command socket to (host_ip, cmd_port) (0 picks a free port), handshake
        and start the heartbeat. data_port and sensor_port are where the receiver listens."""
        if self._sock is not None:
            raise ControlError("already connected; disconnect first")
        if lidar_port is not None:
            self.lidar_port = lidar_port
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((host_ip, cmd_port))
        except OSError as err:
            sock.close()
            raise ControlError(f"cannot bind the command port {host_ip}:{cmd_port}: {err}") from err
        sock.settimeout(0.05)
        self._sock = sock
        self.lidar_address = (lidar_ip, self.lidar_port)
        self._stop.clear()
        reader = threading.Thread(target=self._read_loop, name="livox-control-rx", daemon=True)
        reader.start()
        self._threads = [reader]
        request = HandshakeRequest(host_ip, data_port, sock.getsockname()[1], sensor_port)
        try:
            ack = self._request(HANDSHAKE, request.pack())
            self._check_ret(HANDSHAKE, ack)
        except ControlError:
            self._shutdown()
            raise
        self.handshake = request
        beat = threading.Thread(target=self._heartbeat_loop, name="livox-heartbeat", daemon=True)
        beat.start()
        self._threads.append(beat)

    def start_sampling(self) -> None:
        self._check_ret(SAMPLING, self._request(SAMPLING, SamplingRequest(True).pack()))

    def stop_sampling(self) -> None:
        self._check_ret(SAMPLING, self._request(SAMPLING, SamplingRequest(False).pack()))

    def set_utc(self, utc: UtcTime | SetUtcRequest) -> None:
        """Send the set-UTC command; the LiDAR applies it at the next PPS edge."""
        request = utc if isinstance(utc, SetUtcRequest) else SetUtcRequest.of(utc)
        self._check_ret(SET_UTC, self._request(SET_UTC, request.pack()))

    def heartbeat(self) -> HeartbeatAck:
        """One heartbeat round trip (the background thread does this every second)."""
        return HeartbeatAck.unpack(self._request(HEARTBEAT, b"", retries=1).data)

    def disconnect(self) -> None:
        """Tell the LiDAR to drop the link, then stop the threads and close the socket."""
        if self._sock is None:
            return
        try:
            if self.connected:
                self._check_ret(DISCONNECT, self._request(DISCONNECT, b""))
        finally:
            self._shutdown()

    def close(self) -> None:
        """Disconnect if connected, ignoring a LiDAR that no longer answers."""
        with contextlib.suppress(ControlError):
            self.disconnect()
        self._shutdown()

    # -- internals --

    def _shutdown(self) -> None:
        self._stop.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads = []
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self.handshake = None

    def _next_seq(self) -> int:
        with self._lock:
            seq = self._seq
            self._seq = (self._seq + 1) & 0xFFFF
            return seq

    def _request(
        self, command: tuple[int, int], body: bytes, *, retries: int | None = None
    ) -> ControlFrame:
        sock, addr = self._sock, self.lidar_address
        if sock is None or addr is None:
            raise ControlError(f"cannot send {command_name(command)}: not connected")
        seq = self._next_seq()
        frame = ControlFrame(CmdType.CMD, seq, command[0], command[1], body).encode()
        pending = _Pending(command)
        with self._lock:
            self._pending[seq] = pending
        tries = self.retries if retries is None else retries
        try:
            for _ in range(tries):
                try:
                    with self._send_lock:
                        sock.sendto(frame, addr)
                except OSError as err:
                    raise ControlError(
                        f"cannot send {command_name(command)} to {addr[0]}:{addr[1]}: {err}"
                    ) from err
                if pending.event.wait(self.timeout_s) and pending.frame is not None:
                    return pending.frame
        finally:
            with self._lock:
                self._pending.pop(seq, None)
        raise ControlError(
            f"no ACK to {command_name(command)} from {addr[0]}:{addr[1]} after {tries} "
            f"{'try' if tries == 1 else 'tries'} of {self.timeout_s:g} s"
        )

    @staticmethod
    def _check_ret(command: tuple[int, int], frame: ControlFrame) -> None:
        ack = GenericAck.unpack(frame.data)
        if ack.ret_code != RET_SUCCESS:
            raise ControlError(
                f"LiDAR refused {command_name(command)}: ret_code {ack.ret_code}, expected 0"
            )

    def _read_loop(self) -> None:
        sock = self._sock
        assert sock is not None
        while not self._stop.is_set():
            try:
                data, (ip, _port) = sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return  # socket closed under us
            if self.lidar_address is not None and ip != self.lidar_address[0]:
                continue
            try:
                frame = decode_frame(data)
            except ControlError:
                self.bad_frames += 1
                continue
            if frame.cmd_type == CmdType.MSG:
                self.messages += 1
                continue
            if frame.cmd_type != CmdType.ACK:
                continue
            with self._lock:
                pending = self._pending.get(frame.seq)
            if pending is None or pending.command != frame.command:
                continue  # a late answer to a request that already gave up
            pending.frame = frame
            pending.event.set()

    def _heartbeat_loop(self) -> None:
        while not self._stop.wait(self.heartbeat_interval_s):
            try:
                ack = self.heartbeat()
            except ControlError:
                self.heartbeats_missed += 1
                continue
            self.last_heartbeat = ack
            self.heartbeats_acked += 1
