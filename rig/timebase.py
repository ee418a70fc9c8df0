"""The toolkit's one time base: integer nanoseconds since the Unix epoch (UTC, no leap seconds),
and the conversions from the clocks the sensors keep.

- GPS time runs ahead of UTC by the leap seconds inserted since 1980-01-06 (`LEAP_SECONDS`);
  LAS files store "adjusted standard GPS time", GPS seconds - 1e9.
- The Livox "GPS" timestamp (type 3) is the UTC date and hour the host set (set-UTC request,
  from a GNSS receiver's RMC sentence) plus microseconds into the hour, packed in a u64.
"""

from __future__ import annotations

import calendar
import time
from dataclasses import dataclass

import numpy as np

from rig.errors import PacketError, SyncError

GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06T00:00:00Z
ADJUSTED_GPS_OFFSET_S = 1e9  # LAS "adjusted standard GPS time" = GPS seconds - 1e9

# GPS - UTC (s) from each leap second on: (Unix seconds of the UTC instant it took effect, offset).
# Instants before 2006 take 2006's offset; a leap second announced later extends this table.
LEAP_SECONDS: tuple[tuple[int, int], ...] = (
    (1_136_073_600, 14),  # 2006-01-01
    (1_230_768_000, 15),  # 2009-01-01
    (1_341_100_800, 16),  # 2012-07-01
    (1_435_708_800, 17),  # 2015-07-01
    (1_483_228_800, 18),  # 2017-01-01
)

_DAYS_IN_MONTH = (0, 31, 29, 31, 30, 31, 30, 31, 31, 30, 31, 30, 31)  # February of a leap year
_DAYS_IN_MONTH_NP = np.array(_DAYS_IN_MONTH)
HOUR_US = 3_600_000_000


# --- GPS and LAS times -----------------------------------------------------------------------------


def _gps_minus_utc_s(unix_s: np.ndarray) -> np.ndarray:
    """GPS - UTC in whole seconds at each UTC instant (Unix seconds)."""
    offset = np.full(np.shape(unix_s), LEAP_SECONDS[0][1], dtype=np.int64)
    for since, leap in LEAP_SECONDS:
        offset[unix_s >= since] = leap
    return offset


def adjusted_gps_to_unix_ns(gps_time: np.ndarray) -> np.ndarray:
    """LAS adjusted standard GPS time (GPS seconds - 1e9, float64) to Unix ns (UTC), int64."""
    gps_s = np.asarray(gps_time, dtype=np.float64) + ADJUSTED_GPS_OFFSET_S
    unix_s = gps_s + GPS_EPOCH_UNIX_S
    # The offset in force at the UTC instant: GPS time minus each candidate offset.
    offset = np.full(unix_s.shape, LEAP_SECONDS[0][1], dtype=np.int64)
    for since, leap in LEAP_SECONDS:
        offset[unix_s - leap >= since] = leap
    whole = np.floor(gps_s)
    ns = np.round((gps_s - whole) * 1e9).astype(np.int64)
    return (whole.astype(np.int64) + GPS_EPOCH_UNIX_S - offset) * 1_000_000_000 + ns


def unix_ns_to_adjusted_gps(t_ns: np.ndarray) -> np.ndarray:
    """Unix ns (UTC) to LAS adjusted standard GPS time (float64 seconds, microseconds kept)."""
    t_ns = np.asarray(t_ns, np.int64)
    leap = _gps_minus_utc_s(t_ns // 1_000_000_000)
    return (t_ns // 1000) * 1e-6 - GPS_EPOCH_UNIX_S + leap - ADJUSTED_GPS_OFFSET_S


# --- calendar --------------------------------------------------------------------------------------


def days_in_month(year: int, month: int) -> int:
    """Days of a month of the proleptic Gregorian calendar (month 1-12)."""
    if month == 2 and not calendar.isleap(year):
        return 28
    return _DAYS_IN_MONTH[month]


def days_from_civil(y: np.ndarray, m: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Days since 1970-01-01 of a proleptic Gregorian date, vectorised (H. Hinnant's algorithm)."""
    y = y - (m <= 2)
    era = np.floor_divide(y, 400)
    yoe = y - era * 400
    mp = (m + 9) % 12
    doy = (153 * mp + 2) // 5 + d - 1
    doe = yoe * 365 + yoe // 4 - yoe // 100 + doy
    return era * 146097 + doe - 719468


def utc_to_ns(year: int, month: int, day: int, hour: int, microsecond: int) -> int:
    """A UTC date, hour and microseconds into the hour (4-digit year) as Unix ns."""
    return calendar.timegm((year, month, day, hour, 0, 0)) * 1_000_000_000 + microsecond * 1_000


@dataclass(frozen=True)
class UtcTime:
    """A UTC time to whole seconds, as an NMEA RMC sentence gives it (the PPS edge gives the
    sub-second part). year: 4 digits, 2000-2255 (the request carries year - 2000 in one byte)."""

    year: int
    month: int
    day: int
    hour: int
    minute: int
    second: int

    def __post_init__(self) -> None:
        if not 2000 <= self.year <= 2255:
            raise SyncError(f"year must be 2000 to 2255, got {self.year}")
        if not 1 <= self.month <= 12:
            raise SyncError(f"month must be 1 to 12, got {self.month}")
        dim = days_in_month(self.year, self.month)
        if not 1 <= self.day <= dim:
            raise SyncError(
                f"day must be 1 to {dim} in {self.year}-{self.month:02d}, got {self.day}"
            )
        if not (0 <= self.hour <= 23 and 0 <= self.minute <= 59 and 0 <= self.second <= 59):
            raise SyncError(
                f"time of day must be 00:00:00 to 23:59:59, got "
                f"{self.hour:02d}:{self.minute:02d}:{self.second:02d}"
            )

    @property
    def microsecond_of_hour(self) -> int:
        """(minute * 60 + second) * 1e6, as the SDK's RMC parser fills the set-UTC request."""
        return (self.minute * 60 + self.second) * 1_000_000

    def to_ns(self) -> int:
        """ns since the Unix epoch."""
        return (
            calendar.timegm((self.year, self.month, self.day, self.hour, self.minute, self.second))
            * 1_000_000_000
        )

    @staticmethod
    def from_ns(ns: int) -> UtcTime:
        """The UTC time of `ns` since the Unix epoch, fractional seconds dropped."""
        t = time.gmtime(ns // 1_000_000_000)
        return UtcTime(t.tm_year, t.tm_mon, t.tm_mday, t.tm_hour, t.tm_min, t.tm_sec)


# --- Livox timestamp type 3 ------------------------------------------------------------------------


def utc_stamp_fields(raw: np.ndarray) -> tuple[np.ndarray, ...]:
    """(year, month, day, hour, microseconds) of raw u64 type-3 stamps, int64 each."""
    raw = np.asarray(raw).astype(np.uint64)
    year = (raw & 0xFF).astype(np.int64) + 2000
    month = ((raw >> 8) & 0xFF).astype(np.int64)
    day = ((raw >> 16) & 0xFF).astype(np.int64)
    hour = ((raw >> 24) & 0xFF).astype(np.int64)
    us = (raw >> 32).astype(np.int64)
    return year, month, day, hour, us


def gps_stamp_valid(raw: np.ndarray) -> np.ndarray:
    """Which raw u64 stamps of timestamp type 3 hold a possible UTC date and time."""
    year, month, day, hour, us = utc_stamp_fields(raw)
    month_ok = (month >= 1) & (month <= 12)
    leap = (year % 4 == 0) & ((year % 100 != 0) | (year % 400 == 0))
    dim = _DAYS_IN_MONTH_NP[np.where(month_ok, month, 0)] - ((month == 2) & ~leap)
    return month_ok & (day >= 1) & (day <= dim) & (hour < 24) & (us < HOUR_US)


def gps_stamp_ok(year: int, month: int, day: int, hour: int, us: int) -> bool:
    """One type-3 stamp's fields (4-digit year) hold a possible UTC date and time."""
    return (
        1 <= month <= 12 and 1 <= day <= days_in_month(year, month) and hour < 24 and us < HOUR_US
    )


def gps_stamp_to_ns(raw: np.ndarray) -> np.ndarray:
    """Raw u64 stamps of timestamp type 3 (the UTC struct) to Unix ns (int64)."""
    year, month, day, hour, us = utc_stamp_fields(raw)
    days = days_from_civil(year, month, day)
    return (days * 86_400 + hour * 3_600) * 1_000_000_000 + us * 1_000


def ns_to_gps_stamp(ns: np.ndarray | int) -> np.ndarray:
    """Unix ns to raw u64 stamps of timestamp type 3 (sub-microsecond truncated). PacketError
    outside the years 2000 to 2255 that the stamp's year byte holds."""
    ns = np.atleast_1d(np.asarray(ns, np.int64))
    hour_start_s = (ns // 3_600_000_000_000) * 3_600
    us = (ns - hour_start_s * 1_000_000_000) // 1_000
    t = hour_start_s.astype("datetime64[s]")
    years = t.astype("datetime64[Y]").astype(np.int64) + 1970
    months = t.astype("datetime64[M]").astype(np.int64) % 12 + 1
    days = (t.astype("datetime64[D]") - t.astype("datetime64[M]")).astype(np.int64) + 1
    hours = (t - t.astype("datetime64[D]")).astype(np.int64) // 3_600
    if np.any((years < 2000) | (years > 2255)):
        raise PacketError(
            f"GPS time stamps hold years 2000 to 2255, got {years.min()}..{years.max()}"
        )
    return (
        (years - 2000).astype(np.uint64)
        | months.astype(np.uint64) << np.uint64(8)
        | days.astype(np.uint64) << np.uint64(16)
        | hours.astype(np.uint64) << np.uint64(24)
        | us.astype(np.uint64) << np.uint64(32)
    )
