"""Live Livox point and IMU datagrams from a UDP socket, collected into batches.

A dedicated thread reads the socket with `recvmsg_into` straight into a preallocated batch buffer,
so the Python work per datagram is one system call, a header check of a few byte reads and four
list appends. Each full (or 50 ms old) batch is checked for timestamp gaps with numpy and handed
over as a `DatagramBatch` (buffer + offsets + lengths, what `rig.livox.decode_datagrams` takes) to
the consumer thread through a queue, so a slow consumer (a file writer) never holds up the socket.

Malformed datagrams (too short, wrong protocol version, unknown data type, length that does not fit
the data type, reserved or impossible timestamp) are counted by reason, with the same reason names
as `decode_datagrams`, and left out of the batches; the receiver never stops on bad data.

Gaps: a point packet whose stamp is more than `gap_factor` expected packet spacings (samples x
point interval of its data type, 399,360 ns for a Tele-15) after the previous packet of the same
data type and timestamp type counts as one gap, and round(jump / spacing) - 1 packets as missing.
A jump backwards or of more than `max_jump_s` is a clock step, counted apart (`time_jumps`), as is a
change of timestamp type (e.g. from PTP to GPS after a set-UTC).
"""

from __future__ import annotations

import dataclasses
import itertools
import queue
import select
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from rig.errors import RigError
from rig.live.protocol import HOST_DATA_PORT
from rig.livox import (
    DATA_TYPES,
    HEADER_DTYPE,
    HEADER_SIZE,
    PAYLOAD_SIZE_BY_TYPE,
    PROTOCOL_VERSION,
    DataType,
    TimestampType,
    stamps_to_ns,
)
from rig.timebase import gps_stamp_ok

DEFAULT_RCVBUF = 8 * 1024 * 1024
SLOT_SIZE = 2048  # room for one datagram; larger ones are truncated by the kernel, counted bad
BAD_REASONS = ("truncated", "version", "data_type", "length", "timestamp")
_TRUNCATED, _VERSION, _DATA_TYPE, _LENGTH, _TIMESTAMP = range(5)

# Linux socket options that the socket module does not name: kernel receive time of each datagram
# as a struct timespec in the ancillary data.
_SO_TIMESTAMPNS = 35 if sys.platform.startswith("linux") else None
_TIMESPEC_SIZE = 16

_SIZE_BY_TYPE = tuple(int(s) for s in PAYLOAD_SIZE_BY_TYPE)  # a tuple indexes fastest per datagram
_NS_STAMP_TYPES = frozenset(
    int(t) for t in (TimestampType.NO_SYNC, TimestampType.PTP, TimestampType.PPS)
)


def _gps_stamp_ok(buf: bytearray, pos: int) -> bool:
    """The UTC struct of a timestamp-type-3 header at `pos` holds a possible date and time."""
    us = int.from_bytes(buf[pos + 14 : pos + 18], "little")
    return gps_stamp_ok(buf[pos + 10] + 2000, buf[pos + 11], buf[pos + 12], buf[pos + 13], us)


@dataclass(frozen=True)
class DatagramBatch:
    """Good datagrams received back to back.

    buffer: uint8, the datagrams at `offsets` with `lengths` (int64, (n,)); gaps between them are
    unused. recv_ns: (n,) int64, host receive time (kernel stamp where available), ns since the
    Unix epoch. source_index: (n,) int64 into `sources`, the (ip, port) each datagram came from.
    """

    buffer: np.ndarray
    offsets: np.ndarray
    lengths: np.ndarray
    recv_ns: np.ndarray
    source_index: np.ndarray
    sources: tuple[tuple[str, int], ...]

    def __len__(self) -> int:
        return len(self.offsets)

    def payload(self, i: int) -> bytes:
        o = int(self.offsets[i])
        return self.buffer[o : o + int(self.lengths[i])].tobytes()

    def payloads(self) -> list[bytes]:
        """Every datagram as bytes, in arrival order."""
        view = self.buffer.data
        return [
            view[o : o + n].tobytes() for o, n in zip(self.offsets.tolist(), self.lengths.tolist())
        ]


@dataclass(frozen=True)
class ReceiverStats:
    """Counts so far. packets/bytes: good datagrams; bad: malformed datagrams by reason;
    points: point slots in the good point packets (no-return slots included)."""

    packets: int
    bytes: int
    point_packets: int
    imu_packets: int
    points: int
    gaps: int
    missing: int
    time_jumps: int
    bad: dict[str, int] = field(default_factory=dict)
    elapsed_s: float = 0.0

    @property
    def bad_count(self) -> int:
        return sum(self.bad.values())


@dataclass
class StreamCounts:
    """The good packets' counts by kind, and the gaps and clock steps between point packets."""

    point_packets: int = 0
    imu_packets: int = 0
    points: int = 0  # point slots of the point packets, no-return slots included
    gaps: int = 0  # jumps of more than gap_factor packet spacings between point packets
    missing: int = 0  # point packets those gaps would have held
    time_jumps: int = 0  # clock steps: a jump back or past max_jump_s, a timestamp type change


class _GapTracker:
    """Gap counting across batches, vectorised per batch."""

    def __init__(self, gap_factor: float, max_jump_ns: int) -> None:
        self.gap_factor = gap_factor
        self.max_jump_ns = max_jump_ns
        self.last: dict[int, tuple[int, int]] = {}  # data type -> (timestamp_type, stamp ns)
        self.counts = StreamCounts()

    def update(self, headers: np.ndarray) -> None:
        c = self.counts
        dts = headers["data_type"]
        for dt in np.unique(dts).tolist():
            sel = dts == dt
            info = DATA_TYPES[dt]
            if info.data_type == DataType.IMU:
                c.imu_packets += int(sel.sum())
                continue
            h = headers[sel]
            c.point_packets += len(h)
            c.points += len(h) * info.points_per_packet
            tt = h["timestamp_type"].astype(np.int64)
            ns = stamps_to_ns(h["timestamp"], tt)
            if dt in self.last:
                prev_tt, prev_ns = self.last[dt]
                tt = np.concatenate([[prev_tt], tt])
                ns = np.concatenate([[prev_ns], ns])
            self.last[dt] = (int(tt[-1]), int(ns[-1]))
            if len(ns) < 2:
                continue
            spacing = info.samples * info.point_interval_ns
            jump = np.diff(ns)
            same = tt[1:] == tt[:-1]
            step = same & ((jump < 0) | (jump > self.max_jump_ns))
            gap = same & ~step & (jump > self.gap_factor * spacing)
            c.time_jumps += int(step.sum()) + int((~same).sum())
            c.gaps += int(gap.sum())
            c.missing += int(np.maximum(np.rint(jump[gap] / spacing) - 1, 1).sum())


class UdpReceiver:
    """Receive Livox datagrams on (bind, port); port 0 picks a free port (see `.port`).

    The socket is bound on construction. `start()` runs the receiving thread until `stop()`, the
    duration, or `max_packets` good packets; `batches()` yields the batches until then. `run()` does
    both and calls a callback per batch in the calling thread.
    """

    def __init__(
        self,
        bind: str = "0.0.0.0",
        port: int = HOST_DATA_PORT,
        *,
        rcvbuf: int = DEFAULT_RCVBUF,
        batch_bytes: int = 1 << 20,
        flush_interval_s: float = 0.05,
        gap_factor: float = 1.5,
        max_jump_s: float = 10.0,
    ) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            self._sock.bind((bind, port))
        except OSError as err:
            self._sock.close()
            raise RigError(f"cannot listen for LiDAR data on {bind}:{port}: {err}") from err
        # Linux doubles the request for bookkeeping and caps it at net.core.rmem_max.
        self.rcvbuf = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        self._kernel_stamps = False
        if _SO_TIMESTAMPNS is not None:
            try:
                self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._kernel_stamps = True
            except OSError:
                pass
        self._sock.setblocking(False)
        self.address: tuple[str, int] = self._sock.getsockname()
        self._batch_bytes = max(batch_bytes, 2 * SLOT_SIZE)
        self._flush_interval_s = flush_interval_s
        self._gaps = _GapTracker(gap_factor, int(max_jump_s * 1e9))
        self._packets = 0
        self._bytes = 0
        self._bad = [0] * len(BAD_REASONS)
        self._t0: float | None = None
        self._t1: float | None = None
        self._queue: queue.SimpleQueue[DatagramBatch | None] = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    @property
    def port(self) -> int:
        return self.address[1]

    def __enter__(self) -> UdpReceiver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self, *, duration_s: float | None = None, max_packets: int | None = None) -> None:
        if self._thread is not None:
            raise RigError("the receiver is already running; a receiver runs once")
        self._thread = threading.Thread(
            target=self._loop, args=(duration_s, max_packets), name="livox-udp-rx", daemon=True
        )
        self._t0 = time.monotonic()
        self._thread.start()

    def stop(self) -> None:
        """Ask the thread to stop; it hands over what it holds and ends the batch stream."""
        self._stop.set()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout_s: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout_s)

    def batches(self, poll_s: float = 0.1) -> Iterator[DatagramBatch]:
        """Batches in arrival order until the receiver stops. Waits in steps of `poll_s` so that
        Ctrl-C reaches the calling thread."""
        if self._thread is None:
            raise RigError("start() the receiver before reading batches")
        while True:
            try:
                batch = self._queue.get(timeout=poll_s)
            except queue.Empty:
                continue
            if batch is None:
                if self._error is not None:
                    raise RigError(f"the receiver thread failed: {self._error}") from self._error
                return
            yield batch

    def run(
        self,
        callback: Callable[[DatagramBatch], None] | None = None,
        *,
        duration_s: float | None = None,
        max_packets: int | None = None,
    ) -> ReceiverStats:
        """Receive until the duration, `max_packets` or `stop()`; return the final counts."""
        self.start(duration_s=duration_s, max_packets=max_packets)
        try:
            for batch in self.batches():
                if callback is not None:
                    callback(batch)
        finally:
            self.stop()
            self.join()
        return self.stats()

    def stats(self) -> ReceiverStats:
        """A snapshot of the counts (safe to call from any thread while running)."""
        end = self._t1 if self._t1 is not None else time.monotonic()
        return ReceiverStats(
            self._packets,
            self._bytes,
            **dataclasses.asdict(self._gaps.counts),
            bad={r: n for r, n in zip(BAD_REASONS, self._bad) if n},
            elapsed_s=0.0 if self._t0 is None else end - self._t0,
        )

    def close(self) -> None:
        self.stop()
        self.join(2.0)
        self._sock.close()

    # -- the receiving thread --

    def _loop(self, duration_s: float | None, max_packets: int | None) -> None:
        try:
            self._receive(duration_s, max_packets)
        except BaseException as err:  # handed to the consumer, never lost
            self._error = err
        finally:
            self._t1 = time.monotonic()
            self._queue.put(None)

    def _receive(self, duration_s: float | None, max_packets: int | None) -> None:
        sock = self._sock
        recv = sock.recvmsg_into
        anc_size = socket.CMSG_SPACE(_TIMESPEC_SIZE) if self._kernel_stamps else 0
        sizes = _SIZE_BY_TYPE
        bad = self._bad
        stop = self._stop
        deadline = None if duration_s is None else time.monotonic() + duration_s
        limit = -1 if max_packets is None else max_packets
        flush_s = self._flush_interval_s
        capacity = self._batch_bytes
        trunc = socket.MSG_TRUNC
        kernel = self._kernel_stamps
        ns_types = _NS_STAMP_TYPES
        gps, gps_ok = int(TimestampType.GPS), _gps_stamp_ok
        now_ns = time.time_ns
        done = False
        while not done:
            buf = bytearray(capacity)
            mv = memoryview(buf)
            offs: list[int] = []
            lens: list[int] = []
            ancs: list = []
            addrs: list = []
            pos = 0
            end = capacity - SLOT_SIZE
            started = time.monotonic()
            while pos <= end:
                try:
                    n, anc, flags, addr = recv([mv[pos : pos + SLOT_SIZE]], anc_size)
                except BlockingIOError:
                    now = time.monotonic()
                    if stop.is_set() or (deadline is not None and now >= deadline):
                        done = True
                        break
                    if offs and now - started >= flush_s:
                        break
                    wait = flush_s if deadline is None else min(flush_s, deadline - now)
                    select.select((sock,), (), (), max(wait, 0.0))
                    continue
                if n < HEADER_SIZE:
                    bad[_TRUNCATED] += 1
                elif flags & trunc:
                    bad[_LENGTH] += 1
                elif buf[pos] != PROTOCOL_VERSION:
                    bad[_VERSION] += 1
                elif sizes[buf[pos + 9]] != n:
                    bad[_DATA_TYPE if sizes[buf[pos + 9]] == 0 else _LENGTH] += 1
                elif (tt := buf[pos + 8]) not in ns_types and (tt != gps or not gps_ok(buf, pos)):
                    bad[_TIMESTAMP] += 1
                else:
                    offs.append(pos)
                    lens.append(n)
                    ancs.append(anc if kernel else now_ns())
                    addrs.append(addr)
                    pos += n
                    self._bytes += n
                    self._packets += 1
                    if self._packets == limit:
                        done = True
                        break
            if offs:
                self._queue.put(self._finish_batch(buf, offs, lens, ancs, addrs))
            # A socket that never runs dry reaches here with each full buffer.
            if stop.is_set() or (deadline is not None and time.monotonic() >= deadline):
                done = True

    def _finish_batch(self, buf, offs, lens, ancs, addrs) -> DatagramBatch:
        raw = np.frombuffer(buf, np.uint8)
        offsets = np.asarray(offs, np.int64)
        lengths = np.asarray(lens, np.int64)
        headers = raw[offsets[:, None] + np.arange(HEADER_SIZE)].view(HEADER_DTYPE).reshape(-1)
        self._gaps.update(headers)
        table: dict[tuple[str, int], int] = {}
        index = np.fromiter((table.setdefault(a, len(table)) for a in addrs), np.int64, len(addrs))
        times = _kernel_times(ancs) if self._kernel_stamps else np.asarray(ancs, np.int64)
        return DatagramBatch(raw, offsets, lengths, times, index, tuple(table))


def _kernel_times(ancs: list) -> np.ndarray:
    """Receive stamps from each datagram's SCM_TIMESTAMPNS ancillary data (a struct timespec);
    the current time for any datagram that came without one."""
    now = time.time_ns()
    out = np.empty(len(ancs), np.int64)
    ok = [bool(a) and len(a[0][2]) >= _TIMESPEC_SIZE for a in ancs]
    if all(ok):
        ts = np.frombuffer(b"".join(a[0][2][:_TIMESPEC_SIZE] for a in ancs), np.int64)
        return ts[0::2] * 1_000_000_000 + ts[1::2]
    for i, (a, good) in enumerate(zip(ancs, ok)):
        out[i] = now
        if good:
            sec, nsec = np.frombuffer(a[0][2][:_TIMESPEC_SIZE], np.int64)
            out[i] = int(sec) * 1_000_000_000 + int(nsec)
    return out


def source_runs(batch: DatagramBatch) -> list[tuple[int, int, tuple[str, int]]]:
    """(start, end, source) of each run of consecutive datagrams from one source, in order."""
    idx = batch.source_index
    if not len(idx):
        return []
    cuts = [0, *(np.flatnonzero(np.diff(idx)) + 1).tolist(), len(idx)]
    return [(lo, hi, batch.sources[int(idx[lo])]) for lo, hi in itertools.pairwise(cuts)]
