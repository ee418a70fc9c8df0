"""NMEA 0183 sentences from a GNSS receiver: RMC fixes (UTC, position, speed over ground), the
speed track of a recorded log, and the distance driven between two instants.

As in the Livox SDK, a sentence must carry a valid `*hh` checksum, and an RMC sentence's date and
time come from fields 9 (ddmmyy) and 1 (hhmmss[.ss]). Only `$GPRMC` and `$GNRMC` are RMC fixes;
the other sentences a receiver mixes in ($GPGGA, $GPGSA, ...) are skipped by the log readers.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.errors import SyncError
from rig.timebase import UtcTime

RMC_TALKERS = ("GP", "GN")  # the ones the Livox SDK accepts: GPS only and multi-constellation
MAX_LINE = 1024  # NMEA allows 82 characters; longer lines are garbage


def nmea_checksum(body: str) -> int:
    """XOR of the characters between '$' and '*'."""
    c = 0
    for ch in body.encode("ascii", "replace"):
        c ^= ch
    return c


def split_sentence(line: str) -> list[str]:
    """Check an NMEA sentence ('$...*hh', surrounding whitespace allowed) and return its fields,
    the address ('GPRMC') first. SyncError if the frame or the checksum is wrong."""
    s = line.strip()
    if not s.startswith("$"):
        raise SyncError(f"NMEA sentence must start with '$', got {s[:20]!r}")
    star = s.rfind("*")
    if star < 0 or len(s) != star + 3:
        raise SyncError(f"NMEA sentence must end in '*hh' (checksum), got {s[-8:]!r}")
    body, given = s[1:star], s[star + 1 :]
    try:
        want = int(given, 16)
    except ValueError:
        raise SyncError(f"NMEA checksum must be two hex digits, got {given!r}") from None
    got = nmea_checksum(body)
    if got != want:
        raise SyncError(f"NMEA checksum mismatch: sentence says {want:02X}, computed {got:02X}")
    return body.split(",")


@dataclass(frozen=True)
class RmcFix:
    """One RMC sentence. valid: status A (active); V (void) means the receiver has no fix and its
    time must not be used. lat_deg/lon_deg: WGS84 degrees, north/east positive (None when empty)."""

    talker: str
    utc: UtcTime
    valid: bool
    lat_deg: float | None
    lon_deg: float | None
    speed_knots: float | None
    course_deg: float | None
    fraction_s: float  # the fractional seconds of field 1, dropped from `utc`


def _angle(value: str, hemi: str, deg_digits: int, name: str) -> float | None:
    if not value:
        return None
    try:
        deg = int(value[:deg_digits])
        minutes = float(value[deg_digits:])
    except ValueError:
        raise SyncError(f"RMC {name} must be {'d' * deg_digits}mm.mmmm, got {value!r}") from None
    if hemi not in ("NS" if name == "latitude" else "EW"):
        raise SyncError(f"RMC {name} hemisphere must be {'N/S' if name == 'latitude' else 'E/W'}")
    out = deg + minutes / 60.0
    return -out if hemi in ("S", "W") else out


def _float(value: str, name: str) -> float | None:
    if not value:
        return None
    try:
        return float(value)
    except ValueError:
        raise SyncError(f"RMC {name} must be a number, got {value!r}") from None


def parse_rmc(line: str) -> RmcFix:
    """Parse a `$GPRMC`/`$GNRMC` sentence; SyncError if it is another sentence or malformed."""
    fields = split_sentence(line)
    address = fields[0]
    if len(address) != 5 or address[2:] != "RMC" or address[:2] not in RMC_TALKERS:
        raise SyncError(f"expected a $GPRMC or $GNRMC sentence, got ${address}")
    if len(fields) < 10:
        raise SyncError(f"RMC sentence needs at least 10 fields, got {len(fields)}")
    hms, status, date = fields[1], fields[2], fields[9]
    if len(hms) < 6 or not hms[:6].isdigit():
        raise SyncError(f"RMC time must be hhmmss[.ss], got {hms!r}")
    if len(date) != 6 or not date.isdigit():
        raise SyncError(f"RMC date must be ddmmyy, got {date!r}")
    if status not in ("A", "V"):
        raise SyncError(f"RMC status must be A (active) or V (void), got {status!r}")
    frac = 0.0
    if len(hms) > 6:
        if hms[6] != "." or not hms[7:].isdigit():
            raise SyncError(f"RMC time must be hhmmss[.ss], got {hms!r}")
        frac = float("0" + hms[6:]) if len(hms) > 7 else 0.0
    utc = UtcTime(
        2000 + int(date[4:6]), int(date[2:4]), int(date[0:2]),
        int(hms[0:2]), int(hms[2:4]), int(hms[4:6]),
    )  # fmt: skip
    return RmcFix(
        talker=address[:2],
        utc=utc,
        valid=status == "A",
        lat_deg=_angle(fields[3], fields[4], 2, "latitude"),
        lon_deg=_angle(fields[5], fields[6], 3, "longitude"),
        speed_knots=_float(fields[7], "speed"),
        course_deg=_float(fields[8], "course"),
        fraction_s=frac,
    )


def format_rmc(
    utc_ns: int,
    lat_deg: float,
    lon_deg: float,
    speed_knots: float = 0.0,
    course_deg: float = 0.0,
    *,
    talker: str = "GP",
    valid: bool = True,
) -> str:
    """A `$GPRMC` sentence (no line ending; NMEA lines end in CRLF) with its checksum.

    utc_ns: ns since the Unix epoch, written to 1/100 s. lat_deg/lon_deg: degrees, north/east
    positive, written to 1e-5 minutes."""
    cs_total = int(utc_ns) // 10_000_000  # centiseconds
    t = time.gmtime(cs_total // 100)
    hms = f"{t.tm_hour:02d}{t.tm_min:02d}{t.tm_sec:02d}.{cs_total % 100:02d}"
    date = f"{t.tm_mday:02d}{t.tm_mon:02d}{t.tm_year % 100:02d}"
    body = ",".join(
        [
            f"{talker}RMC",
            hms,
            "A" if valid else "V",
            *_format_angle(lat_deg, 2, "NS"),
            *_format_angle(lon_deg, 3, "EW"),
            f"{speed_knots:.2f}",
            f"{course_deg % 360.0:.2f}",
            date,
            "",  # magnetic variation
            "",
            "A" if valid else "N",  # mode (NMEA 2.3): autonomous / not valid
        ]
    )
    return f"${body}*{nmea_checksum(body):02X}"


MPS_PER_KNOT = 1852.0 / 3600.0


@dataclass(frozen=True)
class SpeedTrack:
    """Speed over ground along a drive, from RMC fixes. utc_ns: (N,) int64 ns since the Unix
    epoch, increasing; speed_mps: (N,) float64 metres per second. skipped: lines of the log that
    were not a usable RMC fix (other sentences, bad checksums, void fixes, no speed)."""

    utc_ns: np.ndarray
    speed_mps: np.ndarray
    skipped: int = 0


def speed_track(lines: Iterable[str]) -> SpeedTrack:
    """The speed over ground of the valid RMC fixes among NMEA `lines`. A serial log mixes in
    other sentences and tears lines when the port is opened mid-sentence, so every line that is
    not a usable fix is skipped and counted, not raised. Fixes are ordered by time; a repeated
    time keeps its first fix."""
    times, speeds, skipped = [], [], 0
    for line in lines:
        line = line.strip()
        if not line:
            continue
        if "$" in line:  # garbage before the sentence, as `GnssTimeSync.feed_line` allows
            line = line[line.rfind("$") :]
        try:
            fix = parse_rmc(line)
        except SyncError:
            skipped += 1
            continue
        if not fix.valid or fix.speed_knots is None:
            skipped += 1
            continue
        times.append(fix.utc.to_ns() + round(fix.fraction_s * 1e9))
        speeds.append(fix.speed_knots * MPS_PER_KNOT)
    t = np.asarray(times, np.int64)
    v = np.asarray(speeds, np.float64)
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.ones(len(t), bool)
    keep[1:] = t[1:] != t[:-1]
    return SpeedTrack(t[keep], v[keep], skipped + int((~keep).sum()))


def read_speed_track(path: str | Path) -> SpeedTrack:
    """`speed_track` of an NMEA log file (one sentence a line, any line ending); SyncError if
    the file cannot be read as text."""
    try:
        text = Path(path).read_text(encoding="ascii", errors="replace")
    except OSError as err:
        raise SyncError(f"cannot read the NMEA log {path}: {err}") from err
    return speed_track(text.splitlines())


MAX_FIX_GAP_NS = 3_000_000_000  # longer without a fix (a tunnel, void fixes): speed unknown


def travelled_m(
    track: SpeedTrack, t0_ns: np.ndarray, t1_ns: np.ndarray, max_gap_ns: int = MAX_FIX_GAP_NS
) -> np.ndarray:
    """Distance driven between t0_ns and t1_ns ((M,) int64, Unix ns, either order), metres:
    the integral of the speed, linear between fixes. NaN where an interval is not inside the
    track's time span (before the first or after the last fix), crosses a gap of more than
    max_gap_ns between fixes (a straight line through a tunnel's missing fixes is a guess), or
    the track has fewer than two fixes. -> (M,) float64, >= 0.

    The fixes give the vehicle's speed, so on a curve a camera off the rear axle moves slightly
    more or less than this; at road curvatures the difference is well under a per cent."""
    t0 = np.asarray(t0_ns, np.int64)
    t1 = np.asarray(t1_ns, np.int64)
    lo, hi = np.minimum(t0, t1), np.maximum(t0, t1)
    out = np.full(lo.shape, np.nan)
    t, v = track.utc_ns, track.speed_mps
    if len(t) < 2:
        return out
    # Cumulative distance at each fix (trapezoids), then the quadratic inside each interval.
    dt = np.diff(t).astype(np.float64) * 1e-9
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])

    def at(x: np.ndarray, k: np.ndarray) -> np.ndarray:  # distance at x, inside interval k
        tau = (x - t[k]).astype(np.float64) * 1e-9
        slope = (v[k + 1] - v[k]) / dt[k]
        return cum[k] + v[k] * tau + 0.5 * slope * tau**2

    # The fix intervals k_lo..k_hi hold the span; it is unknown if any of them is a long gap.
    k_lo = np.clip(np.searchsorted(t, lo, side="right") - 1, 0, len(t) - 2)
    k_hi = np.clip(np.searchsorted(t, hi, side="left") - 1, 0, len(t) - 2)
    gaps = np.concatenate([[0], np.cumsum(np.diff(t) > max_gap_ns)])
    bridged = gaps[np.maximum(k_hi, k_lo) + 1] - gaps[k_lo] > 0
    ok = (lo >= t[0]) & (hi <= t[-1]) & ~bridged
    # >= 0 despite rounding
    out[ok] = np.maximum(at(hi[ok], k_hi[ok]) - at(lo[ok], k_lo[ok]), 0.0)
    return out


def _format_angle(deg: float, deg_digits: int, hemis: str) -> tuple[str, str]:
    hemi = hemis[0] if deg >= 0 else hemis[1]
    total_min = round(abs(deg) * 60.0, 5)
    d, m = divmod(total_min, 60.0)
    return f"{int(d):0{deg_digits}d}{m:08.5f}", hemi
