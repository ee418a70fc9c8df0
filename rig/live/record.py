"""Recording a live Livox sensor to an LVX or pcap file: `record(out, options, monitor)`.

The steps: listen on the data port; unless listening only, find the LiDAR (its address, or its
discovery broadcast) and connect (handshake, heartbeat); start the GNSS time sync when asked;
open the writer the output's suffix calls for; start sampling and write every batch the
receiver hands over until the duration, the packet count or Ctrl-C; then stop sampling and
disconnect. The first Ctrl-C or SIGTERM ends the recording cleanly, after writing what was
received (the file is complete); a second one interrupts as usual.

What happens on the way (the LiDAR found, the counts after each batch, a warning) goes to a
`RecordMonitor`, which the shell turns into its live display.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import signal
import threading
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Protocol

from rig.errors import ControlError, FormatError, RigError
from rig.live.control import DiscoveredLidar, LidarControl, local_address_towards
from rig.live.gnss import GnssTimeSync, SyncCounts
from rig.live.protocol import BROADCAST_PORT, HOST_CMD_PORT, HOST_DATA_PORT, LIDAR_CMD_PORT
from rig.live.receiver import DatagramBatch, ReceiverStats, UdpReceiver, source_runs
from rig.livox import DEVICE_TYPE_TELE15
from rig.recording import DatagramFile, LvxDevice, LvxWriter, PcapWriter

OUTPUT_SUFFIXES = (".lvx", ".pcap")
_SignalHandler = Callable[[int, FrameType | None], object] | int | signal.Handlers | None
LVX_FRAME_MS = 50


@dataclass(frozen=True)
class RecordOptions:
    """How to reach the sensor and when to stop. Times in seconds.

    lidar_ip: the LiDAR's address; None with `discover` waits for its broadcast instead.
    host_ip: this host's address on the LiDAR's network; None binds every address and connects
    from the one the OS routes to the LiDAR from. data_port / cmd_port: 0 picks a free port.
    broadcast_code: the LVX device code when the LiDAR is not discovered.
    duration_s / max_packets: stop after this long / this many good packets (None: Ctrl-C).
    gnss_url: a pyserial URL of the NMEA receiver whose RMC sentences set the LiDAR's UTC.
    control: False only listens on the data port (no handshake; the sensor streams already).
    """

    lidar_ip: str | None = None
    discover: bool = False
    host_ip: str | None = None
    data_port: int = HOST_DATA_PORT
    cmd_port: int = HOST_CMD_PORT
    lidar_port: int = LIDAR_CMD_PORT
    broadcast_port: int = BROADCAST_PORT
    discover_timeout_s: float = 3.0
    timeout_s: float = 0.5
    broadcast_code: str = ""
    duration_s: float | None = None
    max_packets: int | None = None
    gnss_url: str | None = None
    gnss_baud: int = 9600
    control: bool = True


@dataclass(frozen=True)
class RecordStatus:
    """The counts so far: the receiver's, the heartbeats the LiDAR missed (None without the
    control link) and the GNSS sync's (None without it)."""

    stats: ReceiverStats
    heartbeats_missed: int | None
    gnss: SyncCounts | None


@dataclass(frozen=True)
class RecordResult:
    """What `record` wrote: `packets` datagrams to `path`; interrupted: ended by Ctrl-C or
    SIGTERM; status: the final counts; lidar: the LiDAR discovery found (None without
    discovery)."""

    path: Path
    packets: int
    interrupted: bool
    status: RecordStatus
    lidar: DiscoveredLidar | None


class RecordMonitor(Protocol):
    """What `record` tells its caller as it goes.

    found: the LiDAR discovery found; recording: a context around the receiving loop (a live
    display); status: the counts after each batch; warning: a problem that does not stop the
    recording (a stop-sampling command the LiDAR did not acknowledge).
    """

    def found(self, lidar: DiscoveredLidar) -> None: ...

    def recording(self) -> AbstractContextManager[object]: ...

    def status(self, status: RecordStatus) -> None: ...

    def warning(self, message: str) -> None: ...


class _Quiet:
    """The monitor of a caller that wants none."""

    def found(self, lidar: DiscoveredLidar) -> None:
        pass

    def recording(self) -> AbstractContextManager[object]:
        return contextlib.nullcontext()

    def status(self, status: RecordStatus) -> None:
        pass

    def warning(self, message: str) -> None:
        pass


def check_output(path: Path) -> str:
    """The output's suffix, lower case; FormatError unless it is .lvx or .pcap."""
    suffix = path.suffix.lower()
    if suffix not in OUTPUT_SUFFIXES:
        raise FormatError(f"output must end in .lvx or .pcap, got {path.name!r}")
    return suffix


def record(
    out: str | Path, options: RecordOptions, monitor: RecordMonitor | None = None
) -> RecordResult:
    """Record the sensor to `out` (.lvx or .pcap) until the duration, the packet count or Ctrl-C.

    RigError (ControlError, SyncError, FormatError...) when the link or the GNSS port cannot be
    set up, or when no packet arrives (nothing is written then).
    """
    out = Path(out)
    suffix = check_output(out)
    show = monitor if monitor is not None else _Quiet()
    control: LidarControl | None = None
    sync: GnssTimeSync | None = None
    lidar: DiscoveredLidar | None = None
    code, host_ip = options.broadcast_code, options.host_ip
    with UdpReceiver(options.host_ip or "0.0.0.0", options.data_port) as rx:
        try:
            if options.control:
                control = LidarControl(
                    lidar_port=options.lidar_port,
                    broadcast_port=options.broadcast_port,
                    timeout_s=options.timeout_s,
                )
                lidar_ip, lidar_port = options.lidar_ip, options.lidar_port
                if options.discover:
                    lidar = control.discover(options.discover_timeout_s)
                    lidar_ip, lidar_port, code = lidar.ip, lidar.port, lidar.info.broadcast_code
                    show.found(lidar)
                if lidar_ip is None:
                    raise RigError("recording with control needs the LiDAR's address or discovery")
                host_ip = host_ip or local_address_towards(lidar_ip, lidar_port)
                control.connect(
                    lidar_ip, host_ip, rx.port, options.cmd_port, rx.port, lidar_port=lidar_port
                )
            if options.gnss_url:
                sync = GnssTimeSync.open(options.gnss_url, options.gnss_baud, control=control)
            writer, write = _open_writer(out, suffix, code, (host_ip or "0.0.0.0", rx.port))
            with writer:
                rx.start(duration_s=options.duration_s, max_packets=options.max_packets)
                if control is not None:
                    control.start_sampling()
                if sync is not None:
                    sync.start()
                ctrl_c = _StopOnCtrlC(rx.stop)
                try:
                    with show.recording():
                        for batch in rx.batches():
                            write(batch)
                            show.status(_status(rx.stats(), control, sync))
                finally:
                    interrupted = ctrl_c.restore()
                stats = rx.stats()
                if stats.packets == 0:
                    writer.abort()
                    raise RigError(
                        f"no Livox packets arrived on {rx.address[0]}:{rx.port} "
                        f"in {stats.elapsed_s:.1f} s; nothing written"
                    )
        finally:
            if sync is not None:
                sync.stop()
            if control is not None:
                _stop_sampling(control, show)
    return RecordResult(out, writer.count, interrupted, _status(stats, control, sync), lidar)


def _open_writer(
    out: Path, suffix: str, code: str, dst: tuple[str, int]
) -> tuple[DatagramFile, Callable[[DatagramBatch], None]]:
    """The output file and how a batch goes into it. dst: the receiving address (pcap)."""
    if suffix == ".pcap":
        pcap = PcapWriter(out)
        return pcap, functools.partial(write_batch_pcap, pcap, dst=dst)
    device = LvxDevice(broadcast_code=code, device_type=DEVICE_TYPE_TELE15)
    lvx = LvxWriter(out, [device], LVX_FRAME_MS)
    return lvx, functools.partial(write_batch_lvx, lvx)


def _stop_sampling(control: LidarControl, show: RecordMonitor) -> None:
    """Stop sampling if still connected (a refusal is only a warning), then disconnect."""
    try:
        if control.connected:
            control.stop_sampling()
    except ControlError as err:
        show.warning(str(err))
    control.close()


def _status(
    stats: ReceiverStats, control: LidarControl | None, sync: GnssTimeSync | None
) -> RecordStatus:
    return RecordStatus(
        stats,
        None if control is None else control.heartbeats_missed,
        None if sync is None else dataclasses.replace(sync.counts),
    )


def write_batch_pcap(writer: PcapWriter, batch: DatagramBatch, dst: tuple[str, int]) -> None:
    """Append a batch to a pcap in arrival order, each datagram with its real source address
    and receive time; dst: the address the datagrams were received on."""
    for lo, hi, src in source_runs(batch):
        writer.write_datagrams(
            batch.buffer,
            batch.offsets[lo:hi],
            batch.lengths[lo:hi],
            batch.recv_ns[lo:hi],
            src,
            dst,
        )


def write_batch_lvx(writer: LvxWriter, batch: DatagramBatch, device_index: int = 0) -> None:
    """Append a batch to an LVX file as packages of device `device_index`."""
    writer.write_datagrams(batch.buffer, batch.offsets, batch.lengths, device_index)


class _StopOnCtrlC:
    """The first Ctrl-C or SIGTERM (systemd, docker and `timeout` stop a program with it) calls
    `stop`: the recording ends after writing what was received, never in the middle of a write;
    a second one interrupts as usual. `restore()` says whether it fired. Signal handlers belong
    to the main thread: elsewhere this does nothing."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, stop: Callable[[], None]) -> None:
        self.fired = False
        self._stop = stop
        self._previous: dict[int, _SignalHandler] = {}
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._handle) for sig in self.SIGNALS}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.fired = True
        self._put_back()
        self._stop()

    def _put_back(self) -> None:
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous = {}

    def restore(self) -> bool:
        self._put_back()
        return self.fired
