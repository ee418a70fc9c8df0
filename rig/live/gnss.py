"""GNSS time for the LiDAR: NMEA RMC sentences from a serial port, turned into set-UTC commands.

The Livox GPS sync takes a PPS pulse on the sensor's sync cable plus, once a second, the UTC time of
that pulse as a set-UTC command (cmd set 1, id 0x0A) built from the receiver's `$GPRMC`/`$GNRMC`
sentence; after it the packets carry timestamp type 3. As in the Livox SDK, the sentence must carry
a valid `*hh` checksum, the date and time come from fields 9 (ddmmyy) and 1 (hhmmss), and the
fractional seconds are dropped (the PPS edge gives the sub-second timing). Other sentences ($GPGGA,
$GPGSA, ...) are ignored, so a receiver that mixes them in works.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol, Self

from rig.errors import ControlError, SyncError
from rig.live.control import LidarControl
from rig.live.protocol import SetUtcRequest
from rig.nmea import MAX_LINE, RMC_TALKERS, parse_rmc
from rig.timebase import UtcTime


class SerialPort(Protocol):
    """What the sync reads from: a pyserial port (or anything with these two methods)."""

    def readline(self, size: int = -1, /) -> bytes: ...

    def close(self) -> None: ...


def rmc_set_utc_request(line: str) -> SetUtcRequest:
    """The set-UTC request for an RMC sentence; SyncError if malformed or void (no fix)."""
    fix = parse_rmc(line)
    if not fix.valid:
        raise SyncError("RMC status V (void): the receiver has no fix, its time is not usable")
    return SetUtcRequest.of(fix.utc)


def open_serial(url: str = "/dev/ttyUSB0", baud: int = 9600, *, timeout_s: float = 0.2) -> Any:
    """A pyserial port at `baud` 8N1 (the Livox sample's settings); `url` may be any pyserial URL,
    e.g. 'loop://' in tests. SyncError if it cannot be opened."""
    import serial

    try:
        return serial.serial_for_url(
            url,
            baudrate=baud,
            bytesize=serial.EIGHTBITS,
            parity=serial.PARITY_NONE,
            stopbits=serial.STOPBITS_ONE,
            timeout=timeout_s,
        )
    except (serial.SerialException, ValueError) as err:
        raise SyncError(f"cannot open the GNSS serial port {url!r}: {err}") from err


@dataclass
class SyncCounts:
    """What the sync has read, and the set-UTC commands it sent."""

    lines: int = 0
    rmc: int = 0  # RMC sentences among the lines
    void: int = 0  # RMC sentences without a fix (no usable time)
    bad: int = 0  # checksum errors, malformed sentences, garbage
    other: int = 0  # sentences other than RMC ($GPGGA, $GPGSA, ...)
    synced: int = 0  # set-UTC commands the LiDAR acknowledged
    sync_failures: int = 0  # set-UTC commands it did not


class GnssTimeSync:
    """Read NMEA lines from a serial port and send one set-UTC per valid RMC sentence.

    on_time: called with each valid RMC's `UtcTime`; by default `control.set_utc`. Keeps going on
    every bad line and refused command, and counts them (`counts`). Use `feed_line` directly, or
    `start()` a reading thread (`stop()`, or a context manager).
    """

    def __init__(
        self,
        port: SerialPort | None,
        *,
        control: LidarControl | None = None,
        on_time: Callable[[UtcTime], None] | None = None,
    ) -> None:
        if on_time is None:
            if control is None:
                raise SyncError("GnssTimeSync needs a LidarControl or an on_time callback")
            on_time = control.set_utc
        self._port = port
        self._on_time = on_time
        self.counts = SyncCounts()
        self.last_utc: UtcTime | None = None
        self.last_error: str | None = None
        self._partial = b""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @staticmethod
    def open(
        url: str = "/dev/ttyUSB0",
        baud: int = 9600,
        *,
        control: LidarControl | None = None,
        on_time: Callable[[UtcTime], None] | None = None,
    ) -> GnssTimeSync:
        return GnssTimeSync(open_serial(url, baud), control=control, on_time=on_time)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def feed_line(self, raw: bytes | str) -> UtcTime | None:
        """Handle one line; returns the time sent when it was a valid RMC sentence."""
        counts = self.counts
        counts.lines += 1
        text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw
        start = text.rfind("$")  # garbage before the sentence (line noise at start-up)
        if start < 0:
            if text.strip():
                counts.bad += 1
            return None
        text = text[start:].strip()
        address = text[1:6]
        if address[2:5] != "RMC" or address[:2] not in RMC_TALKERS:
            counts.other += 1
            return None
        try:
            fix = parse_rmc(text)
        except SyncError as err:
            counts.bad += 1
            self.last_error = str(err)
            return None
        counts.rmc += 1
        if not fix.valid:
            counts.void += 1
            return None
        try:
            self._on_time(fix.utc)
        except ControlError as err:
            counts.sync_failures += 1
            self.last_error = str(err)
            return None
        counts.synced += 1
        self.last_utc = fix.utc
        return fix.utc

    def poll(self) -> UtcTime | None:
        """Read and handle one line (waits up to the port's timeout)."""
        if self._port is None:
            raise SyncError("this GnssTimeSync has no serial port to read; use feed_line")
        chunk = self._port.readline(MAX_LINE)
        if not chunk:
            return None
        # readline returns a partial line when the timeout strikes mid-sentence: keep it.
        self._partial += chunk
        if not self._partial.endswith(b"\n") and len(self._partial) < MAX_LINE:
            return None
        line, self._partial = self._partial, b""
        return self.feed_line(line)

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="gnss-sync", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the reading thread and close the port."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._port is not None:
            with contextlib.suppress(OSError):
                self._port.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll()
            except OSError as err:  # a vanished serial port must not kill the recording
                self.last_error = f"reading the GNSS port failed: {err}"
                self.counts.bad += 1
                self._stop.wait(0.5)
