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

from rig.control import LidarControl, SetUtcRequest
from rig.errors import ControlError, SyncError
from rig.nmea import MAX_LINE, RMC_TALKERS, parse_rmc
from rig.timebase import UtcTime

__all__ = ["GnssTimeSync", "open_serial", "rmc_set_utc_request"]


def rmc_set_utc_request(line: str) -> SetUtcRequest:
    """The set-UTC request for an RMC sentence; SyncError if malformed or void (no fix)."""
    fix = parse_rmc(line)
    if not fix.valid:
        raise SyncError("RMC status V (void): the receiver has no fix, its time is not usable")
    return SetUtcRequest.of(fix.utc)


def open_serial(url: str = "/dev/ttyUSB0", baud: int = 9600, *, timeout_s: float = 0.2):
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


class GnssTimeSync:
    """Read NMEA lines from a serial port and send one set-UTC per valid RMC sentence.

    on_time: called with each valid RMC's `UtcTime`; by default `control.set_utc`. Counts lines,
    RMC sentences, void fixes, bad lines (checksum, malformed, garbage) and other sentences, and
    keeps going on all of them; a set-UTC the LiDAR does not acknowledge counts in `sync_failures`.
    Use `feed_line` directly, or `start()` a reading thread (`stop()`, or a context manager).
    """

    def __init__(
        self,
        port,
        *,
        control: LidarControl | None = None,
        on_time: Callable[[UtcTime], None] | None = None,
    ) -> None:
        if on_time is None and control is None:
            raise SyncError("GnssTimeSync needs a LidarControl or an on_time callback")
        self._port = port
        self._on_time = on_time if on_time is not None else control.set_utc
        self.lines = 0
        self.rmc = 0
        self.void = 0
        self.bad = 0
        self.other = 0
        self.synced = 0
        self.sync_failures = 0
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

    def __enter__(self) -> GnssTimeSync:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def feed_line(self, raw: bytes | str) -> UtcTime | None:
        """Handle one line; returns the time sent when it was a valid RMC sentence."""
        self.lines += 1
        text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw
        start = text.rfind("$")  # garbage before the sentence (line noise at start-up)
        if start < 0:
            if text.strip():
                self.bad += 1
            return None
        text = text[start:].strip()
        address = text[1:6]
        if address[2:5] != "RMC" or address[:2] not in RMC_TALKERS:
            self.other += 1
            return None
        try:
            fix = parse_rmc(text)
        except SyncError as err:
            self.bad += 1
            self.last_error = str(err)
            return None
        self.rmc += 1
        if not fix.valid:
            self.void += 1
            return None
        try:
            self._on_time(fix.utc)
        except ControlError as err:
            self.sync_failures += 1
            self.last_error = str(err)
            return None
        self.synced += 1
        self.last_utc = fix.utc
        return fix.utc

    def poll(self) -> UtcTime | None:
        """Read and handle one line (waits up to the port's timeout)."""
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
        with contextlib.suppress(OSError):
            self._port.close()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self.poll()
            except OSError as err:  # a vanished serial port must not kill the recording
                self.last_error = f"reading the GNSS port failed: {err}"
                self.bad += 1
                self._stop.wait(0.5)
